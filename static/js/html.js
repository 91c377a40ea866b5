// Markup built from strings: every value put into an html`…` template is escaped unless it is
// itself markup made here, so data (file names, ids, topics, messages) always reaches the page as
// text. The page sets markup only through setHTML / appendHTML, never innerHTML with a string.

const ENTITIES = { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" };

export function escapeHtml(value) {
  return String(value ?? "").replace(/[&<>"']/g, (c) => ENTITIES[c]);
}

class Markup {
  constructor(text) {
    this.text = text;
  }

  toString() {
    return this.text;
  }
}

// A value as markup: markup as is, a list piece by piece, anything else escaped (as a template
// literal would print it, so `${undefined}` still reads "undefined").
function piece(value) {
  if (value instanceof Markup) return value.text;
  if (Array.isArray(value)) return value.map(piece).join("");
  return escapeHtml(String(value));
}

export function html(strings, ...values) {
  let text = strings[0];
  values.forEach((value, i) => {
    text += piece(value) + strings[i + 1];
  });
  return new Markup(text);
}

// `items` with `separator` (markup) between them.
export function joinHtml(items, separator) {
  return new Markup(items.map(piece).join(piece(separator)));
}

function checked(markup) {
  // A plain string here would be unescaped data: refuse it rather than render it.
  if (!(markup instanceof Markup)) throw new TypeError("markup must come from html`…`");
  return markup.text;
}

export function setHTML(element, markup) {
  element.innerHTML = checked(markup);
}

export function appendHTML(element, markup) {
  element.insertAdjacentHTML("beforeend", checked(markup));
}

// A link target from the server: only a path on this site (never javascript: or another host).
export function sitePath(url) {
  const text = String(url ?? "");
  return text.startsWith("/") && !text.startsWith("//") ? text : "#";
}
