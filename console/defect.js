// The defect page: what it is, its sightings on a small map with their media, its merge and
// status history, and the workflow buttons (operators), which refuse a stale change: the
// PATCH carries the ETag read with the page (If-Match), so a defect someone else changed
// since is reloaded instead of overwritten.

import { api, ApiError, seg } from './api.js';
import { coaBadge, el, EVIDENCE, fill, num, toast, when } from './ui.js';

/* global L */

/** The workflow's buttons: the status each sets and from which statuses it applies. */
const ACTIONS = [
  { to: 'acknowledged', label: 'Acknowledge', from: ['open'] },
  { to: 'dispatched', label: 'Dispatch a crew', from: ['open', 'acknowledged'] },
  { to: 'resolved', label: 'Resolve', from: ['open', 'acknowledged', 'dispatched'] },
  { to: 'false_positive', label: 'False positive', from: ['open', 'acknowledged', 'dispatched'] },
  { to: 'open', label: 'Reopen', from: ['acknowledged', 'dispatched', 'resolved', 'false_positive'] },
];

function isWebLink(u) {
  return typeof u === 'string' && /^https?:\/\//i.test(u);
}

function media(m) {
  if (!m) return '—';
  return el('span', { class: 'media' }, Object.entries(m).map(([k, v]) => (isWebLink(v)
    ? el('a', { href: v, target: '_blank', rel: 'noopener noreferrer', title: `${k}: ${v}` },
      /\.(jpe?g|png|webp|gif)$/i.test(v) ? el('img', { src: v, alt: `${k} frame`, loading: 'lazy', class: 'thumb' }) : k)
    : el('code', { title: 'not a web link' }, `${k}: ${v}`))));
}

export async function defectPage(ctx, site, id) {
  document.title = `${id} · pvfleet`;
  const { data: d, etag } = await api(`/api/v1/sites/${seg(site)}/defects/${seg(id)}`);
  if (d.defect_id !== id) {
    // Followed a merge: show the survivor under its own id.
    history.replaceState(null, '', `#/sites/${seg(site)}/defects/${seg(d.defect_id)}`);
  }
  const comment = el('textarea', { id: 'comment', rows: 2, maxlength: 2000, placeholder: 'What was found or done (kept in the audit trail)' });
  const buttons = el('div', { class: 'actions', role: 'group', 'aria-label': 'Workflow' });
  const status = el('p', { class: 'status-line' }, 'Status: ', el('strong', { id: 'status' }, d.status.replace('_', ' ')));

  async function change(to) {
    for (const b of buttons.querySelectorAll('button')) b.disabled = true;
    try {
      await api(`/api/v1/sites/${seg(site)}/defects/${seg(d.defect_id)}`, {
        method: 'PATCH',
        headers: etag ? { 'If-Match': etag } : {},
        json: { status: to, comment: comment.value.trim() || undefined, expected_status: d.status },
      });
      toast(`Defect ${d.defect_id}: ${to.replace('_', ' ')}`);
      await defectPage(ctx, site, d.defect_id);
    } catch (e) {
      if (e instanceof ApiError && (e.status === 412 || e.status === 409)) {
        toast('Someone changed this defect since you opened it: here it is as it is now. Check, then try again.', 'error');
        await defectPage(ctx, site, d.defect_id);
        return;
      }
      toast(e.message, 'error');
      for (const b of buttons.querySelectorAll('button')) b.disabled = false;
    }
  }

  if (ctx.canWork) {
    fill(buttons, ACTIONS.filter((a) => a.from.includes(d.status)).map((a) => el('button', {
      type: 'button', class: a.to === 'false_positive' ? 'secondary' : 'primary', 'data-status': a.to,
      onclick: () => change(a.to),
    }, a.label)));
  }

  const mapEl = el('div', { id: 'defect-map', class: 'map small', role: 'img', 'aria-label': 'The defect and its sightings' });
  const facts = [
    ['Class', d.label && d.label !== d.class ? `${d.class} (reported as ${d.label})` : d.class], ['CoA', coaBadge(d.coa)], ['ΔT', `${num(d.delta_t_k, 1)} K`],
    ['Peak temperature', `${num(d.temp_peak_c, 1)} °C`], ['Evidence', `${d.evidence.state}: ${EVIDENCE[d.evidence.state] || ''}`],
    ['p(real)', num(d.evidence.p_real, 2)], ['Sightings', `${d.observations} by ${d.uavs} UAV(s) over ${d.flights} flight(s)`],
    ['First seen', when(d.first_seen)], ['Last seen', when(d.last_seen)],
    ['Power loss', `${num(d.power_loss_fraction * 100, 0)} % of the module`], ['Media', media(d.media)],
  ];
  fill(ctx.main,
    el('nav', { class: 'crumbs', 'aria-label': 'Breadcrumb' },
      el('a', { href: '#/sites' }, 'Sites'), ' › ', el('a', { href: `#/sites/${seg(site)}` }, site), ' › ', d.defect_id),
    el('div', { class: 'title-row' }, el('h1', {}, `${d.class.replace(/_/g, ' ')} `, coaBadge(d.coa))),
    el('div', { class: 'split' },
      el('section', {},
        status,
        ctx.canWork ? el('div', { class: 'work' }, el('label', { for: 'comment' }, 'Comment'), comment, buttons) : null,
        el('dl', { class: 'facts' }, facts.map(([k, v]) => [el('dt', {}, k), el('dd', {}, v)]))),
      el('section', {}, mapEl)),
    el('h2', {}, `Sightings (${d.observation_list.length})`),
    el('div', { class: 'scroll' }, el('table', { class: 'grid', id: 'sightings' },
      el('thead', {}, el('tr', {}, ['Captured', 'UAV', 'Flight', 'Class', 'Conf.', 'Temp °C', 'Module', 'Media'].map((h) => el('th', { scope: 'col' }, h)))),
      el('tbody', {}, d.observation_list.map((o) => el('tr', {},
        el('td', {}, when(o.captured_utc)), el('td', {}, o.uav), el('td', {}, o.flight_id || '—'),
        el('td', {}, o.label), el('td', { class: 'n' }, num(o.conf, 2)), el('td', { class: 'n' }, num(o.temp_c, 1)),
        el('td', {}, o.module_id || '—'), el('td', {}, media(o.media))))))),
    el('h2', {}, 'Status history'),
    d.status_history.length
      ? el('ol', { class: 'history', id: 'history' }, d.status_history.map((h) => el('li', {},
        el('strong', {}, `${h.from.replace('_', ' ')} → ${h.to.replace('_', ' ')}`), ` ${when(h.at)} by ${h.by}`,
        h.comment ? [': ', el('q', {}, h.comment)] : null)))
      : el('p', { class: 'muted', id: 'history' }, 'No change yet.'),
    el('h2', {}, 'Merges'),
    d.merged_from.length
      ? el('ul', {}, d.merged_from.map((m) => el('li', {}, `${m.from} merged in ${when(m.merged_at)}: ${m.reason}`)))
      : el('p', { class: 'muted' }, 'None: this defect was never merged with another.'));

  const map = L.map(mapEl, { zoomSnap: 0.25, maxZoom: 25, attributionControl: false });
  const ring = d.polygon && d.polygon.coordinates ? d.polygon.coordinates[0].map(([lon, lat]) => [lat, lon]) : [];
  const layers = [];
  if (ring.length) layers.push(L.polygon(ring, { color: '#111', weight: 2, fillOpacity: 0.15 }));
  for (const o of d.observation_list) {
    layers.push(L.circleMarker([o.centroid_wgs84[0], o.centroid_wgs84[1]], {
      radius: 5, color: '#111', weight: 1, fillColor: '#0072B2', fillOpacity: 0.9,
    }).bindTooltip(`${o.uav} · ${when(o.captured_utc)}`));
  }
  const group = L.featureGroup(layers).addTo(map);
  if (layers.length) map.fitBounds(group.getBounds(), { maxZoom: 24, padding: [20, 20] });
  else map.setView([d.centroid_wgs84[0], d.centroid_wgs84[1]], 22);

}
