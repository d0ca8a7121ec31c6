// The Sites page: each site's open defects by CoA and by evidence state, affected kW, the
// last flight and the flights of the last 30 days.

import { api, seg } from './api.js';
import { coaCount, el, EVIDENCE, fill, num, when } from './ui.js';

export async function sitesPage(ctx) {
  document.title = 'Sites · pvfleet';
  fill(ctx.main, el('h1', {}, 'Sites'), el('p', { class: 'muted' }, 'Loading…'));
  const { data } = await api('/api/v1/sites');
  const details = await Promise.all(
    data.sites.map((s) => api(`/api/v1/sites/${seg(s.site_id)}`).then((r) => r.data)),
  );
  const rows = details.map((d) => {
    const coa = d.open_by_severity || {};
    const ev = d.open_by_evidence || {};
    return el('tr', {},
      el('th', { scope: 'row' },
        el('a', { href: `#/sites/${seg(d.site_id)}` }, d.name || d.site_id),
        el('div', { class: 'muted small' }, d.site_id)),
      el('td', { class: 'n' }, el('strong', {}, String(d.open_defects))),
      el('td', { class: 'n' }, coaCount(3, coa.safety || 0)),
      el('td', { class: 'n' }, coaCount(2, coa.thermal || 0)),
      el('td', { class: 'n' }, coaCount(1, coa.none || 0)),
      el('td', {}, Object.keys(EVIDENCE).map((k) => el('div', { class: `ev ev-${k}` }, `${k}: ${ev[k] || 0}`))),
      el('td', { class: 'n' }, num(d.estimated_affected_kw, 1)),
      el('td', {}, when(d.last_report_at)),
      el('td', { class: 'n' }, String(d.flights_last_30_days ?? '—')),
      el('td', {}, el('a', { href: `#/sites/${seg(d.site_id)}/alarms` }, 'Alarms')));
  });
  fill(ctx.main,
    el('h1', {}, 'Sites'),
    details.length === 0
      ? el('p', {}, 'No sites yet. An administrator creates them (pvfleet site create).')
      : el('div', { class: 'scroll' }, el('table', { class: 'grid', id: 'sites' },
        el('caption', {}, 'Open defects need work (open, acknowledged or dispatched) and are not transient.'),
        el('thead', {}, el('tr', {},
          el('th', { scope: 'col' }, 'Site'),
          el('th', { scope: 'col', class: 'n' }, 'Open'),
          el('th', { scope: 'col', class: 'n' }, 'CoA 3 (safety)'),
          el('th', { scope: 'col', class: 'n' }, 'CoA 2 (thermal)'),
          el('th', { scope: 'col', class: 'n' }, 'CoA 1'),
          el('th', { scope: 'col' }, 'By evidence (open status)'),
          el('th', { scope: 'col', class: 'n' }, 'Affected kW'),
          el('th', { scope: 'col' }, 'Last flight'),
          el('th', { scope: 'col', class: 'n' }, 'Flights, 30 days'),
          el('th', { scope: 'col' }, ''))),
        el('tbody', {}, rows))));
}
