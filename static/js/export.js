// Video export of the current view (frame, overlays, markers) over a range of rows.

import { getJSON, sendJSON } from "./api.js";
import { html, setHTML, sitePath } from "./html.js";
import { currentRow, on, state } from "./state.js";

const start = document.getElementById("export-start");
const end = document.getElementById("export-end");
const fps = document.getElementById("export-fps");
const go = document.getElementById("export-go");
const status = document.getElementById("export-status");

on("timeline", (tl) => {
  const row = currentRow() ?? 0;
  start.value = String(row);
  end.value = String(tl.rows[Math.min(tl.rows.length - 1, state.pos + 60)] ?? row);
  fps.value = String(Math.round(tl.fps * 10) / 10);
});

go.addEventListener("click", async () => {
  go.disabled = true;
  status.textContent = "starting…";
  try {
    const overlays = [...state.overlays];
    const job = await sendJSON("POST", "videos", {
      recording: state.recording,
      checkpoint: state.checkpoint || null,
      camera: state.camera,
      peer: state.peer,
      start_row: Number(start.value),
      end_row: Number(end.value),
      overlays,
      opacity: state.opacity,
      led: state.led,
      fps: Number(fps.value),
      width: state.recordingInfo?.cameras.find((c) => c.camera === state.camera)?.width < 640 ? 640 : null,
    });
    await poll(job.id);
  } catch (err) {
    status.textContent = err.message;
  } finally {
    go.disabled = false;
  }
});

async function poll(id) {
  for (;;) {
    const job = await getJSON(`videos/${id}`);
    if (job.status === "done") {
      setHTML(status, html`${job.frames_total} frames: <a href="${sitePath(job.mp4_url)}" download>MP4</a> · <a href="${sitePath(job.frames_url)}" download>PNG frames (zip)</a>`);
      return;
    }
    if (job.status === "failed") {
      status.textContent = `failed: ${job.error}`;
      return;
    }
    status.textContent = `${job.status} ${job.frames_done}/${job.frames_total}`;
    await new Promise((r) => setTimeout(r, 400));
  }
}
