// The site page: the module layout and the defects on a map, the filters of the API, and
// the worklist of the defects in view (sorted and paged as the API sorts and pages), with
// the exports of the current filters.

import { api, download, query, seg } from './api.js';
import { coaBadge, COA, el, EVIDENCE, fill, num, problemBox, STATUSES, toast, when } from './ui.js';
import { DefectLayer, ModuleLayer } from './layers.js';

/* global L */

const PAGE = 50;

const SORTS = {
  severity: 'CoA',
  delta_t_k: 'ΔT',
  first_seen: 'First seen',
  last_seen: 'Last seen',
  conf_max: 'Confidence',
};

function filtersKey(site) {
  return `pvfleet.filters.${site}`;
}

function loadFilters(site) {
  try {
    return JSON.parse(sessionStorage.getItem(filtersKey(site))) || {};
  } catch (_) {
    return {};
  }
}

/** The API's filter parameters of the form's state. */
function filterParams(f) {
  const p = {
    class: f.class, severity: f.severity, status: f.status, evidence: f.evidence,
    flight: f.flight, uav: f.uav,
  };
  if (f.since) p.last_seen_after = new Date(`${f.since}T00:00:00`).toISOString();
  if (f.until) p.last_seen_before = new Date(`${f.until}T23:59:59`).toISOString();
  return p;
}

function select(id, label, options, value, onchange) {
  return el('div', { class: 'field' },
    el('label', { for: id }, label),
    el('select', { id, onchange },
      options.map(([v, text]) => el('option', { value: v, selected: v === (value || '') }, text))));
}

export async function sitePage(ctx, site) {
  document.title = `${site} · pvfleet`;
  const leave = new AbortController();
  window.addEventListener('pv:leave', () => leave.abort(), { once: true });
  const f = loadFilters(site);
  // The map's data is asked for first, beside the page's: it is the largest.
  const pointsPath = () => `/api/v1/sites/${seg(site)}/map/points${query(filterParams(f))}`;
  let pending = { path: pointsPath(), answer: api(pointsPath(), { signal: leave.signal }) };
  const modulesAnswer = api(`/api/v1/sites/${seg(site)}/map/modules`, { signal: leave.signal });
  // Unhandled until awaited below; a failure then shows where it is awaited.
  pending.answer.catch(() => {});
  modulesAnswer.catch(() => {});
  const [{ data: detail }, { data: flights }, { data: uavs }] = await Promise.all([
    api(`/api/v1/sites/${seg(site)}`),
    api(`/api/v1/sites/${seg(site)}/flights`),
    api(`/api/v1/sites/${seg(site)}/uavs`),
  ]);
  // `pages[i]`: the path of page i (the API's `next` links; page 0 is built from the form).
  const state = { sort: '-severity', pages: [null], page: 0, bbox: null, points: null, extent: null };

  const mapEl = el('div', { id: 'map', class: 'map', role: 'region', 'aria-label': 'Map of the site\'s defects' });
  const count = el('p', { id: 'map-count', class: 'muted', 'aria-live': 'polite' }, 'Loading the map…');
  const table = el('div', { id: 'worklist', class: 'scroll' });
  const pager = el('div', { class: 'pager' });
  const form = el('form', { id: 'filters', class: 'filters', onsubmit: (e) => e.preventDefault() });
  const exports = el('div', { class: 'exports' });

  function changed(key) {
    return (e) => {
      f[key] = e.target.value;
      sessionStorage.setItem(filtersKey(site), JSON.stringify(f));
      refresh();
    };
  }

  // The canonical classes come with the map's points (the taxonomy's list).
  const classSelect = select('f-class', 'Class', [['', 'Any class'], ...(f.class ? [[f.class, f.class]] : [])], f.class, changed('class'));
  fill(form,
    classSelect,
    select('f-severity', 'CoA', [['', 'Any CoA'], ['3', 'CoA 3 (safety)'], ['2', 'CoA 2 (thermal)'], ['1', 'CoA 1']], f.severity, changed('severity')),
    select('f-status', 'Status', [['', 'Any status'], ['open,acknowledged,dispatched', 'Needs work'], ...STATUSES.map((s) => [s, s.replace('_', ' ')])], f.status, changed('status')),
    select('f-evidence', 'Evidence', [['', 'Any evidence'], ['confirmed,probable', 'Confirmed or probable'], ...Object.keys(EVIDENCE).map((k) => [k, k])], f.evidence, changed('evidence')),
    el('div', { class: 'field' }, el('label', { for: 'f-since' }, 'Seen from'),
      el('input', { id: 'f-since', type: 'date', value: f.since || '', onchange: changed('since') })),
    el('div', { class: 'field' }, el('label', { for: 'f-until' }, 'Seen until'),
      el('input', { id: 'f-until', type: 'date', value: f.until || '', onchange: changed('until') })),
    select('f-flight', 'Flight', [['', 'Any flight'], ...flights.flights.map((x) => [x.flight_id, `${x.flight_id} (${x.uav})`])], f.flight, changed('flight')),
    select('f-uav', 'UAV', [['', 'Any UAV'], ...uavs.uavs.map((u) => [u.uav_id, u.uav_id])], f.uav, changed('uav')),
    el('button', { type: 'button', class: 'secondary', onclick: () => {
      for (const k of Object.keys(f)) delete f[k];
      sessionStorage.removeItem(filtersKey(site));
      for (const s of form.querySelectorAll('select, input')) s.value = '';
      refresh();
    } }, 'Clear filters'));

  const formats = [
    ['KML', 'defects.kml'], ['KMZ', 'defects.kmz'], ['GeoJSON', 'defects.geojson'], ['CSV', 'defects.csv'],
  ];
  // A network link carries its token in a file made for sharing: the API makes one only
  // for a viewer token of this site alone.
  const linkable = ctx.me.role === 'viewer' && ctx.me.site_ids.length === 1 && ctx.me.site_ids[0] === site;
  if (linkable) formats.push(['Google Earth network link', 'network-link.kml']);
  fill(exports, el('span', { class: 'muted' }, 'Export the filtered defects: '),
    formats.map(([name, file]) => el('button', { type: 'button', class: 'link', onclick: async () => {
      try {
        const bytes = await download(`/api/v1/sites/${seg(site)}/${file}${query(filterParams(f))}`, `${site}-${file}`);
        toast(`${name} saved (${Math.round(bytes / 1024)} KiB)`);
      } catch (e) {
        toast(e.message, 'error');
      }
    } }, name)),
    linkable ? null : el('span', { class: 'muted small' },
      '(A Google Earth network link needs a viewer token of this site alone: it carries the token.)'));

  fill(ctx.main,
    el('nav', { class: 'crumbs', 'aria-label': 'Breadcrumb' }, el('a', { href: '#/sites' }, 'Sites'), ' › ', detail.name || site),
    el('div', { class: 'title-row' },
      el('h1', {}, detail.name || site),
      el('a', { href: `#/sites/${seg(site)}/alarms`, class: 'button secondary' }, 'Alarms'),
      el('a', { href: `#/sites/${seg(site)}/inspections`, class: 'button secondary' }, 'Inspections')),
    el('p', { class: 'muted' }, `${detail.open_defects} open defects · ${num(detail.estimated_affected_kw, 1)} kW affected · ${detail.flights} flights · last report ${when(detail.last_report_at)}`),
    form,
    el('div', { class: 'split' },
      el('section', { class: 'map-pane', 'aria-label': 'Map' }, mapEl, count, legend()),
      el('section', { class: 'list-pane', 'aria-label': 'Worklist' },
        el('h2', {}, 'Worklist ', el('span', { class: 'muted small' }, '(the defects in view)')), table, pager)),
    exports);

  const map = L.map(mapEl, { preferCanvas: true, zoomSnap: 0.25, maxZoom: 23, keyboard: true, attributionControl: true });
  map.attributionControl.setPrefix('Leaflet');
  if (detail.basemap) {
    // The site's orthophoto or basemap (configured; none by default: nothing is fetched).
    L.tileLayer(detail.basemap.url, { maxZoom: 23, maxNativeZoom: 20, attribution: detail.basemap.attribution || '' }).addTo(map);
  }
  const defects = new DefectLayer({ onPick: (id) => { location.hash = `#/sites/${seg(site)}/defects/${seg(id)}`; } });
  // A view until the site's extent comes (the layers need one to draw).
  map.setView([0, 0], 2);
  defects.addTo(map);

  async function loadModules() {
    const { data: modules } = await modulesAnswer;
    if (modules.extent) {
      const [w, s, e, n] = modules.extent;
      state.extent = L.latLngBounds([[s, w], [n, e]]);
      map.fitBounds(state.extent, { animate: false });
    }
    if (modules.modules.length) new ModuleLayer(modules.modules).addTo(map);
  }

  async function loadPoints() {
    count.textContent = 'Loading the defects…';
    const t0 = performance.now();
    // The answer asked for at the start, while the filters are still those it was asked with.
    const path = pointsPath();
    const answer = pending && pending.path === path ? pending.answer : api(path, { signal: leave.signal });
    pending = null;
    const { data } = await answer;
    const n = data.rows.length;
    const pts = {
      ids: new Array(n), lat: new Float64Array(n), lon: new Float64Array(n),
      coa: new Uint8Array(n), transient: new Array(n),
    };
    const transientIdx = data.evidence_states.indexOf('transient');
    for (let i = 0; i < n; i++) {
      const r = data.rows[i];
      pts.ids[i] = r[0];
      pts.lat[i] = r[1];
      pts.lon[i] = r[2];
      pts.coa[i] = r[3];
      pts.transient[i] = r[5] === transientIdx;
    }
    state.points = pts;
    defects.setPoints(pts);
    await defects.drawn();
    const sel = classSelect.querySelector('select');
    if (sel.options.length <= 2) {
      fill(sel, [['', 'Any class'], ...data.classes.map((c) => [c, c.replace(/_/g, ' ')])]
        .map(([v, t]) => el('option', { value: v, selected: v === (f.class || '') }, t)));
    }
    count.textContent = `${n.toLocaleString()} defects on the map (transient ones faded).`;
    performance.mark('pv-map-drawn');
    performance.measure('pv-points', { start: t0 });
  }

  async function loadTable() {
    const params = { ...filterParams(f), sort: state.sort, limit: PAGE, bbox: state.bbox };
    const path = state.pages[state.page] || `/api/v1/sites/${seg(site)}/defects${query(params)}`;
    const t0 = performance.now();
    const { data } = await api(path, { signal: leave.signal });
    renderTable(data);
    performance.measure('pv-table-page', { start: t0 });
    state.pages[state.page + 1] = data.next || null;
    fill(pager,
      el('button', { type: 'button', class: 'secondary', disabled: state.page === 0, onclick: () => { state.page -= 1; loadTable().catch(show); } }, '‹ Previous'),
      el('span', { class: 'muted' }, ` Page ${state.page + 1} `),
      el('button', { type: 'button', class: 'secondary', disabled: !data.next, onclick: () => { state.page += 1; loadTable().catch(show); } }, 'Next ›'));
  }

  function header(key, label) {
    if (!SORTS[key]) return el('th', { scope: 'col' }, label);
    const active = state.sort.replace(/^-/, '') === key;
    const desc = state.sort.startsWith('-');
    return el('th', { scope: 'col', 'aria-sort': active ? (desc ? 'descending' : 'ascending') : 'none' },
      el('button', { type: 'button', class: 'sort', onclick: () => {
        state.sort = active && desc ? key : `-${key}`;
        state.pages = [null];
        state.page = 0;
        loadTable().catch(show);
      } }, label, active ? (desc ? ' ▼' : ' ▲') : ''));
  }

  function renderTable(data) {
    const open = (d) => { location.hash = `#/sites/${seg(site)}/defects/${seg(d.defect_id)}`; };
    fill(table, el('table', { class: 'grid worklist' },
      el('thead', {}, el('tr', {},
        header('severity', 'CoA'), header('class', 'Class'), header('delta_t_k', 'ΔT K'),
        header('evidence', 'Evidence'), header('status', 'Status'),
        header('first_seen', 'First seen'), header('last_seen', 'Last seen'), header('obs', 'Sightings'))),
      el('tbody', {}, data.defects.length === 0
        ? el('tr', {}, el('td', { colspan: 8 }, 'No defect in view matches the filters.'))
        : data.defects.map((d) => el('tr', {
          tabindex: 0, class: `row ev-${d.evidence.state}`, 'data-id': d.defect_id,
          onclick: () => open(d),
          onkeydown: (e) => { if (e.key === 'Enter') open(d); },
          onfocus: () => defects.select(d.defect_id), onmouseenter: () => defects.select(d.defect_id),
        },
        el('td', {}, coaBadge(d.coa)), el('td', {}, d.class), el('td', { class: 'n' }, num(d.delta_t_k, 1)),
        el('td', {}, d.evidence.state), el('td', {}, d.status.replace('_', ' ')),
        el('td', {}, when(d.first_seen)), el('td', {}, when(d.last_seen)), el('td', { class: 'n' }, String(d.observations)))))));
  }

  function show(e) {
    if (e.name === 'AbortError') return;
    fill(table, problemBox(e));
  }

  function refresh() {
    state.pages = [null];
    state.page = 0;
    loadPoints().catch(show);
    loadTable().catch(show);
  }

  // The points and the layout load side by side; the worklist follows the fitted view.
  const points = loadPoints();
  try {
    await loadModules();
  } catch (e) {
    if (e.name === 'AbortError') return;
    throw e;
  }
  // The worklist lists the defects in view: no box while the whole site is in view (the
  // plain list, served from its sort index).
  function viewBox() {
    const b = map.getBounds();
    if (state.extent && b.contains(state.extent)) return null;
    return [b.getWest(), b.getSouth(), b.getEast(), b.getNorth()].map((x) => x.toFixed(7)).join(',');
  }
  map.on('moveend', () => {
    const box = viewBox();
    if (box === state.bbox) return;
    state.bbox = box;
    state.pages = [null];
    state.page = 0;
    loadTable().catch(show);
  });
  state.bbox = viewBox();
  await Promise.all([points, loadTable()]).catch(show);
  performance.mark('pv-site-interactive');
}

function legend() {
  return el('div', { class: 'legend', 'aria-label': 'Legend' },
    [3, 2, 1].map((c) => el('span', { class: 'item' },
      el('span', { class: `glyph coa${c}`, 'aria-hidden': 'true' }, COA[c].glyph), ` ${COA[c].name} (${COA[c].severity})`)),
    el('span', { class: 'item faded' }, '● faded: transient'),
    el('span', { class: 'item' }, '▭ grey: modules'));
}
