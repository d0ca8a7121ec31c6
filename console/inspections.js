// The inspections of a site (each survey's period, flights, validity, coverage and defects)
// and two of them compared on a map: each defect coloured by what became of it (new,
// persisting, worsened, improved, resolved, not covered), with its table and downloads.

import { api, download, query, seg } from './api.js';
import { el, fill, num, toast, when } from './ui.js';
import { DefectLayer, ModuleLayer } from './layers.js';

/* global L */

/**
 * The changes in the API's order, their colours (those of the comparison's SVG map; the
 * page's `.ch-{name}` classes in console.css repeat them: no inline styles under the CSP)
 * and shapes.
 */
export const CHANGES = [
  { name: 'new', colour: '#dc2626', shape: 'triangle', text: 'seen in the later inspection only' },
  { name: 'persisting', colour: '#f59e0b', shape: 'circle', text: 'seen in both, ΔT and CoA within the step' },
  { name: 'worsened', colour: '#7f1d1d', shape: 'triangle', text: 'ΔT up by the step or more, or the CoA up' },
  { name: 'improved', colour: '#2563eb', shape: 'square', text: 'ΔT down by the step or more, or the CoA down' },
  { name: 'resolved', colour: '#16a34a', shape: 'circle', text: 'the later inspection looked and did not see it' },
  { name: 'not_covered', colour: '#9ca3af', shape: 'square', text: 'the later inspection did not look there' },
];

function crumbs(site, ...tail) {
  return el('nav', { class: 'crumbs', 'aria-label': 'Breadcrumb' },
    el('a', { href: '#/sites' }, 'Sites'), ' › ', el('a', { href: `#/sites/${seg(site)}` }, site), ' › ', ...tail);
}

function period(p) {
  return p ? `${when(p.start)} – ${when(p.end)}` : '—';
}

/** `#/sites/S/inspections`: the site's inspections, and a form to compare two. */
export async function inspectionsPage(ctx, site) {
  document.title = `Inspections · ${site} · pvfleet`;
  const { data } = await api(`/api/v1/sites/${seg(site)}/inspections`);
  const list = data.inspections;
  const ids = list.map((i) => i.inspection_id);
  const pick = (id, label, value) => el('div', { class: 'field' },
    el('label', { for: id }, label),
    el('select', { id }, ids.map((v) => el('option', { value: v, selected: v === value }, v))));
  const form = el('form', { class: 'filters', id: 'compare-form', onsubmit: (e) => {
    e.preventDefault();
    const a = form.querySelector('#cmp-a').value;
    const b = form.querySelector('#cmp-b').value;
    if (a === b) return toast('Pick two different inspections.', 'error');
    location.hash = `#/sites/${seg(site)}/inspections/${seg(a)}/compare/${seg(b)}`;
  } },
  pick('cmp-a', 'Earlier', ids[Math.max(0, ids.length - 2)]),
  pick('cmp-b', 'Later', ids[ids.length - 1]),
  el('button', { type: 'submit' }, 'Compare'));
  fill(ctx.main,
    crumbs(site, 'inspections'),
    el('h1', {}, `Inspections of ${site}`),
    list.length === 0
      ? el('p', {}, 'No inspection yet: reports name one in their inspection_id, or an operator groups flights into one (docs/INSPECTIONS.md).')
      : [
        el('div', { class: 'scroll' }, el('table', { class: 'grid', id: 'inspections' },
          el('thead', {}, el('tr', {}, ['Inspection', 'Period', 'Flights', 'UAVs', 'Validity', 'Modules imaged', 'Defects', 'CoA 3', 'CoA 2', 'Report']
            .map((h) => el('th', { scope: 'col' }, h)))),
          el('tbody', {}, list.map((i) => el('tr', {},
            el('td', {}, el('strong', {}, i.inspection_id), i.name && i.name !== i.inspection_id ? el('div', { class: 'muted small' }, i.name) : null),
            el('td', {}, period(i.period)),
            el('td', { class: 'n' }, String(i.flights)), el('td', { class: 'n' }, String(i.uavs)),
            el('td', {}, el('span', { class: `validity v-${i.validity}` }, i.validity)),
            el('td', { class: 'n' }, i.coverage ? `${num(100 * i.coverage.share, 1)} %` : '—'),
            el('td', { class: 'n' }, String(i.defects.total)),
            el('td', { class: 'n' }, String(i.defects.by_severity.safety || 0)),
            el('td', { class: 'n' }, String(i.defects.by_severity.thermal || 0)),
            el('td', {}, el('button', { type: 'button', class: 'link', onclick: () => save(`/api/v1/sites/${seg(site)}/inspections/${seg(i.inspection_id)}/report.pdf`, `${site}-${i.inspection_id}.pdf`, 'PDF report') }, 'PDF'))))))),
        list.length > 1 ? [el('h2', {}, 'Compare two inspections'), form] : null,
      ]);
}

async function save(path, file, name) {
  try {
    const bytes = await download(path, file);
    toast(`${name} saved (${Math.round(bytes / 1024)} KiB)`);
  } catch (e) {
    toast(e.message, 'error');
  }
}

/** `#/sites/S/inspections/A/compare/B`: what became of each defect between A and B. */
export async function comparePage(ctx, site, a, b) {
  document.title = `${a} → ${b} · ${site} · pvfleet`;
  const leave = new AbortController();
  window.addEventListener('pv:leave', () => leave.abort(), { once: true });
  const opts = { include_transient: sessionStorage.getItem('pvfleet.compare.transient') === 'true' ? 'true' : undefined };
  const path = `/api/v1/sites/${seg(site)}/inspections/${seg(a)}/compare/${seg(b)}`;
  const modulesAnswer = api(`/api/v1/sites/${seg(site)}/map/modules`, { signal: leave.signal });
  modulesAnswer.catch(() => {});
  const { data } = await api(`${path}${query(opts)}`, { signal: leave.signal });
  const shown = new Set(CHANGES.map((c) => c.name).filter((c) => c !== 'persisting'));
  const mapEl = el('div', { id: 'map', class: 'map', role: 'region', 'aria-label': 'Map of the defects by change' });
  const table = el('div', { id: 'changes', class: 'scroll' });
  const count = el('p', { id: 'map-count', class: 'muted', 'aria-live': 'polite' });
  const chips = el('div', { class: 'legend changes', id: 'change-legend', 'aria-label': 'Changes: tick to show' },
    CHANGES.map((c) => el('label', { class: 'item', title: c.text },
      el('input', { type: 'checkbox', checked: shown.has(c.name), 'data-change': c.name, onchange: (e) => {
        if (e.target.checked) shown.add(c.name); else shown.delete(c.name);
        draw();
      } }),
      el('span', { class: `glyph ch-${c.name}`, 'aria-hidden': 'true' }, { triangle: '▲', square: '■', circle: '●' }[c.shape]),
      ` ${c.name.replace('_', ' ')} `, el('strong', { class: 'n' }, String(data.counts[c.name] || 0)))));

  fill(ctx.main,
    crumbs(site, el('a', { href: `#/sites/${seg(site)}/inspections` }, 'inspections'), ` › ${a} → ${b}`),
    el('h1', {}, `${a} → ${b}`),
    el('p', { class: 'muted' }, `What became of each defect ${data.include_transient ? '(transient ones included)' : '(transient ones left out)'} between the earlier inspection ${a} and the later ${b}; worse or better means ΔT by ${num(data.step_k, 1)} K or more, or the CoA. Persisting defects are hidden until ticked.`),
    chips,
    el('div', { class: 'compare-tools' },
      el('label', {}, el('input', { type: 'checkbox', id: 'cmp-transient', checked: data.include_transient, onchange: (e) => {
        sessionStorage.setItem('pvfleet.compare.transient', String(e.target.checked));
        window.dispatchEvent(new Event('pv:leave'));
        comparePage(ctx, site, a, b).catch((err) => toast(err.message, 'error'));
      } }), ' include transient defects'),
      el('span', { class: 'muted' }, 'Download: '),
      el('button', { type: 'button', class: 'link', onclick: () => save(`${path}${query({ ...opts, format: 'csv' })}`, `${site}-${a}-${b}.csv`, 'CSV') }, 'CSV'),
      el('button', { type: 'button', class: 'link', onclick: () => save(`${path}${query({ ...opts, format: 'svg' })}`, `${site}-${a}-${b}.svg`, 'SVG map') }, 'SVG map'),
      el('button', { type: 'button', class: 'link', onclick: () => save(`/api/v1/sites/${seg(site)}/inspections/${seg(b)}/report.pdf`, `${site}-${b}.pdf`, 'PDF report') }, `PDF report of ${b}`)),
    el('div', { class: 'split' },
      el('section', { class: 'map-pane', 'aria-label': 'Map' }, mapEl, count),
      el('section', { class: 'list-pane', 'aria-label': 'Defects by change' }, el('h2', {}, 'Defects'), table)));

  const map = L.map(mapEl, { preferCanvas: true, zoomSnap: 0.25, maxZoom: 23, keyboard: true });
  map.attributionControl.setPrefix('Leaflet');
  map.setView([0, 0], 2);
  const open = (id) => { location.hash = `#/sites/${seg(site)}/defects/${seg(id)}`; };
  const layer = new DefectLayer({ styles: CHANGES, onPick: open });
  layer.addTo(map);
  const index = Object.fromEntries(CHANGES.map((c, i) => [c.name, i]));

  function draw() {
    const rows = data.defects.filter((d) => shown.has(d.change));
    const n = rows.length;
    const pts = { ids: new Array(n), lat: new Float64Array(n), lon: new Float64Array(n), style: new Uint8Array(n) };
    rows.forEach((d, i) => {
      pts.ids[i] = d.defect_id;
      [pts.lat[i], pts.lon[i]] = d.centroid_wgs84;
      pts.style[i] = index[d.change];
    });
    layer.setPoints(pts);
    count.textContent = `${n.toLocaleString()} of ${data.defects.length.toLocaleString()} defects on the map.`;
    const side = (s) => (s ? `${num(s.delta_t_k, 1)} K · CoA ${s.coa}` : '—');
    const first = rows.slice(0, 500);
    fill(table, el('table', { class: 'grid' },
      el('thead', {}, el('tr', {}, ['Change', 'Defect', 'Class', a, b].map((h) => el('th', { scope: 'col' }, h)))),
      el('tbody', {}, first.length === 0
        ? el('tr', {}, el('td', { colspan: 5 }, 'No defect with the ticked changes.'))
        : first.map((d) => el('tr', {
          tabindex: 0, class: 'row', 'data-id': d.defect_id, 'data-change': d.change,
          onclick: () => open(d.defect_id), onkeydown: (e) => { if (e.key === 'Enter') open(d.defect_id); },
          onfocus: () => layer.select(d.defect_id), onmouseenter: () => layer.select(d.defect_id),
        },
        el('td', {}, el('span', { class: `ch-${d.change}`, 'aria-hidden': 'true' }, '■ '), d.change.replace('_', ' ')),
        el('td', {}, el('code', {}, d.defect_id)), el('td', {}, d.class),
        el('td', { class: 'n side' }, side(d.a)), el('td', { class: 'n side' }, side(d.b)))))),
    rows.length > first.length ? el('p', { class: 'muted small' }, `The first 500 of ${rows.length}; the CSV has every one.`) : null);
  }

  try {
    const { data: modules } = await modulesAnswer;
    if (modules.extent) {
      const [w, s, e, n] = modules.extent;
      map.fitBounds(L.latLngBounds([[s, w], [n, e]]), { animate: false });
    } else if (data.defects.length) {
      map.fitBounds(L.latLngBounds(data.defects.map((d) => d.centroid_wgs84)), { animate: false, maxZoom: 20 });
    }
    if (modules.modules.length) new ModuleLayer(modules.modules).addTo(map);
  } catch (e) {
    if (e.name === 'AbortError') return;
    throw e;
  }
  draw();
  await layer.drawn();
  performance.mark('pv-compare-drawn');
}
