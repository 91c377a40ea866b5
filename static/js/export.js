// Export of the current view (frame, overlays, markers): a video over a range of rows, or the
// frame on show as a PNG named after its recording, camera and row.

import { ApiError, getJSON, query, sendJSON } from "./api.js";
import { html, setHTML, sitePath } from "./html.js";
import { currentRow, frameParams, on, state } from "./state.js";

const start = document.getElementById("export-start");
const end = document.getElementById("export-end");
const fps = document.getElementById("export-fps");
const go = document.getElementById("export-go");
const status = document.getElementById("export-status");
const saveFrame = document.getElementById("export-frame");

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

// "runs/a/lab.mcap", camera "RM1", row 42 -> "runs_a_lab_RM1_row000042.png": names that sort by
// row and say where a figure came from.
export function frameFileName(recording, camera, row) {
  const stem = String(recording).replace(/\.mcap$/, "").replace(/[^A-Za-z0-9._-]+/g, "_");
  const cam = String(camera ?? "").replace(/[^A-Za-z0-9._-]+/g, "_");
  return `${stem}${cam ? `_${cam}` : ""}_row${String(row).padStart(6, "0")}.png`;
}

saveFrame.addEventListener("click", async () => {
  const row = currentRow();
  if (row === null) return;
  saveFrame.disabled = true;
  try {
    const response = await fetch(`/api/frame${query({ ...frameParams(row), format: "png" })}`, { credentials: "same-origin" });
    if (!response.ok) {
      const body = await response.json().catch(() => ({}));
      throw new ApiError(response.status, typeof body.detail === "string" ? body.detail : `${response.status} ${response.statusText}`);
    }
    const url = URL.createObjectURL(await response.blob());
    const link = document.createElement("a");
    link.href = url;
    link.download = frameFileName(state.recording, state.camera, row);
    link.click();
    setTimeout(() => URL.revokeObjectURL(url), 10_000); // the download has the bytes by then
    status.textContent = `saved ${link.download}`;
  } catch (err) {
    status.textContent = err.message;
  } finally {
    saveFrame.disabled = false;
  }
});
