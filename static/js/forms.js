// Launch forms built from the server's form schema (itself generated from the config dataclasses:
// /api/jobs/forms/train, /api/jobs/forms/eval). Values go back as nested config objects; the
// server checks them and names the field at fault, and the error shows next to that field.

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "dataset") Object.assign(node.dataset, value);
    else if (key === "text") node.textContent = value;
    else node.setAttribute(key, value === true ? "" : value);
  }
  node.append(...children);
  return node;
}

function labelOf(field) {
  return field.label.replace(/ s$/, " [s]").replace(/ px$/, " [px]").replace(/ deg$/, " [deg]");
}

function inputFor(field, options, id) {
  const value = field.default;
  switch (field.kind) {
    case "bool":
      return el("input", { type: "checkbox", id, checked: Boolean(value) });
    case "int":
    case "float":
      return el("input", {
        type: "number", id, step: field.kind === "int" ? "1" : "any",
        value: value ?? "", placeholder: field.nullable ? "none" : undefined,
      });
    case "choice": {
      const select = el("select", { id });
      if (field.nullable) select.append(el("option", { value: "", text: "(none)" }));
      for (const choice of field.choices || []) select.append(el("option", { value: choice, text: choice, selected: choice === value }));
      return select;
    }
    case "checkpoint": {
      const select = el("select", { id });
      // Optional (Train's init_from): empty means none, i.e. fresh weights.
      select.append(el("option", { value: "", text: field.nullable ? "(none: fresh weights)" : "(pick a checkpoint)" }));
      for (const c of options.checkpoints || []) select.append(el("option", { value: c.id, text: `${c.id} · epoch ${c.epoch} · ${c.loss}`, selected: c.id === value }));
      return select;
    }
    case "exclusions": {
      const select = el("select", { id });
      fillExclusions(select, options.exclusions || [], value);
      return select;
    }
    case "recordings": {
      const list = el("div", { class: "checklist", id, role: "group" });
      const ids = options.recordings || [];
      if (!ids.length) list.append(el("span", { class: "muted", text: "no recordings below the data folder" }));
      for (const rec of ids) {
        list.append(el("label", {}, el("input", { type: "checkbox", value: rec.id, checked: (value || []).includes(rec.id) }), ` ${rec.id}`));
      }
      return list;
    }
    case "strings":
      return el("input", { type: "text", id, value: (value || []).join(", "), placeholder: "none" });
    case "numbers":
      // Exact values: a rounded default sent back would be a different config.
      return el("input", { type: "text", id, value: value == null ? "" : value.map(String).join(", "), placeholder: field.nullable ? "none" : `${field.count} numbers` });
    default:
      return el("input", { type: "text", id, value: value ?? "", placeholder: field.nullable ? "none" : "" });
  }
}

// The exclusion lists the audit page exported (ids below the runs folder), keeping `chosen`.
export function fillExclusions(select, lists, chosen = select.value) {
  select.replaceChildren();
  select.append(el("option", { value: "", text: lists.length ? "(none)" : "(none: export one on the Audit page)" }));
  for (const x of lists) {
    select.append(el("option", { value: x.id, text: `${x.id} · ${x.rows} rows · ${x.recordings.join(", ")}` }));
  }
  if (chosen && ![...select.options].some((o) => o.value === chosen)) select.append(el("option", { value: chosen, text: chosen }));
  select.value = chosen ?? "";
}

function fieldFor(field, options, prefix) {
  const id = prefix + field.path.replaceAll(".", "-");
  const wide = ["recordings", "checkpoint", "exclusions"].includes(field.kind);
  const wrap = el("div", { class: `field${wide ? " wide" : ""}${field.kind === "bool" ? " bool" : ""}`, dataset: { field: field.path, kind: field.kind } });
  wrap.append(
    el("label", { for: id }, el("b", { text: labelOf(field) }), " ", el("code", { text: field.path })),
    inputFor(field, options, id),
  );
  if (field.help) wrap.append(el("small", { class: "help", text: field.help }));
  wrap.append(el("div", { class: "field-error", role: "alert" }));
  return wrap;
}

// Build the sections and fields of `schema` into `container`; returns a handle to read and mark
// it. Fields marked advanced keep the recipe's values folded away, one fold per section.
export function buildForm(container, schema, options = {}) {
  container.replaceChildren();
  const prefix = `${schema.kind}-f-`;
  for (const section of schema.sections) {
    const box = el("fieldset", { class: "form-section", dataset: { section: section.name } }, el("legend", { text: section.title }));
    const basic = section.fields.filter((f) => !f.advanced);
    const advanced = section.fields.filter((f) => f.advanced);
    if (basic.length) {
      const grid = el("div", { class: "field-grid" });
      for (const field of basic) grid.append(fieldFor(field, options, prefix));
      box.append(grid);
    }
    if (advanced.length) {
      const grid = el("div", { class: "field-grid" });
      for (const field of advanced) grid.append(fieldFor(field, options, prefix));
      const summary = el("summary", { text: `${advanced.length} more: the recipe's ${section.title.toLowerCase()} settings` });
      box.append(el("details", { class: "advanced", dataset: { section: section.name } }, summary, grid));
    }
    container.append(box);
  }
  return { schema, container };
}

function readValue(wrap, field) {
  const input = wrap.querySelector("input, select, .checklist");
  switch (field.kind) {
    case "bool":
      return input.checked;
    case "int":
    case "float": {
      const text = input.value.trim();
      if (text === "") return field.nullable ? null : text; // the server names the empty field
      const number = Number(text);
      return Number.isFinite(number) ? number : text;
    }
    case "recordings":
      return [...wrap.querySelectorAll("input[type=checkbox]:checked")].map((box) => box.value);
    case "numbers": {
      const text = input.value.trim();
      if (text === "") return field.nullable ? null : [];
      const parts = text.split(/[\s,]+/).filter(Boolean).map(Number);
      return parts.every(Number.isFinite) ? parts : text;
    }
    case "strings":
      return input.value.split(/[\s,]+/).filter(Boolean);
    case "choice":
    case "checkpoint":
    case "exclusions":
      return input.value === "" && field.nullable ? null : input.value;
    default:
      return input.value === "" && field.nullable ? null : input.value;
  }
}

// The form's values as a nested config object (every field: the server merges onto defaults).
export function readForm(handle) {
  const config = {};
  for (const section of handle.schema.sections) {
    for (const field of section.fields) {
      const wrap = handle.container.querySelector(`.field[data-field="${field.path}"]`);
      const parts = field.path.split(".");
      let node = config;
      for (const part of parts.slice(0, -1)) node = node[part] ??= {};
      node[parts.at(-1)] = readValue(wrap, field);
    }
  }
  return config;
}

export function setValue(handle, path, value) {
  const wrap = handle.container.querySelector(`.field[data-field="${path}"]`);
  if (!wrap) return;
  const input = wrap.querySelector("input, select");
  if (wrap.dataset.kind === "recordings") {
    wrap.querySelectorAll("input[type=checkbox]").forEach((box) => (box.checked = (value || []).includes(box.value)));
  } else if (wrap.dataset.kind === "strings") input.value = (value || []).join(", ");
  else if (wrap.dataset.kind === "bool") input.checked = Boolean(value);
  else input.value = value ?? "";
}

// Show `message` next to the field `path` names (or the nearest field inside it); returns it.
export function markError(form, path, message) {
  clearErrors(form);
  let wrap = path ? form.querySelector(`.field[data-field="${CSS.escape(path)}"]`) : null;
  if (!wrap && path) wrap = form.querySelector(`.field[data-field^="${CSS.escape(path)}."]`);
  if (!wrap) return null;
  wrap.classList.add("invalid");
  wrap.querySelector(".field-error").textContent = message;
  wrap.closest("details")?.setAttribute("open", "");
  wrap.scrollIntoView({ block: "center", behavior: "instant" });
  wrap.querySelector("input, select")?.focus({ preventScroll: true });
  return wrap;
}

export function clearErrors(form) {
  form.querySelectorAll(".field.invalid").forEach((wrap) => {
    wrap.classList.remove("invalid");
    wrap.querySelector(".field-error").textContent = "";
  });
}
