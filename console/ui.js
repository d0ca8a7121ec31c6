// Small DOM and formatting helpers shared by the console's pages.

/** Builds an element: el('a', {href: '#/x', class: 'k'}, 'text', child…). */
export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') e.className = v;
    else if (k === 'text') e.textContent = v;
    else if (k.startsWith('on') && typeof v === 'function') e.addEventListener(k.slice(2), v);
    else if (v === true) e.setAttribute(k, '');
    else e.setAttribute(k, String(v));
  }
  for (const c of children.flat(Infinity)) {
    if (c === undefined || c === null || c === false) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

/** Empties `node` and puts `children` in it. */
export function fill(node, ...children) {
  node.replaceChildren();
  for (const c of children.flat(Infinity)) if (c) node.append(c);
  return node;
}

/**
 * The class-of-abnormality styles: Okabe–Ito colours (distinguishable with every common
 * colour-vision deficiency) and a shape each, so colour is never the only cue.
 */
export const COA = {
  1: { name: 'CoA 1', severity: 'none', colour: '#0072B2', shape: 'circle', glyph: '●' },
  2: { name: 'CoA 2', severity: 'thermal', colour: '#E69F00', shape: 'square', glyph: '■' },
  3: { name: 'CoA 3', severity: 'safety', colour: '#D55E00', shape: 'triangle', glyph: '▲' },
};

/** A CoA badge: shape, colour and the words. */
export function coaBadge(coa) {
  const s = COA[coa] || COA[1];
  return el('span', { class: `coa coa${coa}`, title: `Class of abnormality ${coa} (${s.severity})` },
    el('span', { class: 'glyph', 'aria-hidden': 'true' }, s.glyph), ` ${s.name}`);
}

/** The evidence states, strongest first, with what they mean to a crew. */
export const EVIDENCE = {
  confirmed: 'real beyond doubt: seen by two flights or more (p ≥ 0.95)',
  probable: 'likely real (p ≥ 0.5)',
  unconfirmed: 'not enough looks yet to tell',
  transient: 'looked at again and not re-seen: glare or a shadow (p ≤ 0.05)',
};

/** The workflow statuses in order. */
export const STATUSES = ['open', 'acknowledged', 'dispatched', 'resolved', 'false_positive'];

/** A time as the crew reads it: local, `2026-06-08 11:35`, unambiguous in every locale. */
export function when(t) {
  if (!t) return '—';
  const d = new Date(t);
  if (Number.isNaN(d.getTime())) return t;
  const p = (n) => String(n).padStart(2, '0');
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}`;
}

/** A count beside its CoA's shape and colour. */
export function coaCount(coa, n) {
  return el('span', { class: 'coa-count', title: `${COA[coa].name} (${COA[coa].severity})` },
    el('span', { class: `glyph coa${coa}`, 'aria-hidden': 'true' }, COA[coa].glyph), ` ${n}`);
}

/** A number with `digits` decimals, or a dash. */
export function num(x, digits = 1) {
  return x === null || x === undefined ? '—' : Number(x).toFixed(digits);
}

/** A short message at the bottom of the screen (announced to screen readers). */
export function toast(message, kind = 'info') {
  const t = document.getElementById('toast');
  t.className = `toast ${kind}`;
  t.textContent = message;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { t.className = 'toast'; t.textContent = ''; }, 6000);
}

/** An error box with the API's words. */
export function problemBox(err) {
  const fields = (err.problem && err.problem.errors) || [];
  return el('div', { class: 'problem', role: 'alert' },
    el('strong', {}, err.title || 'Something went wrong'),
    el('p', {}, err.message),
    fields.length ? el('ul', {}, fields.map((f) => el('li', {}, `${f.pointer || '(body)'}: ${f.detail}`))) : null);
}
