// The alarms page: the site's SCADA journal, live (polls `after_seq` every few seconds),
// newest first, each code explained.

import { api, query, seg } from './api.js';
import { coaBadge, el, fill, num, when } from './ui.js';

const POLL_MS = 5000;
const KEEP = 500;

/** The journal's event codes (docs/SCADA.md). */
const EVENTS = {
  1: ['raised', 'a new defect to act on (glare never alarms); one split off another; a resolved one seen again; one reopened by an operator; a transient one seen again'],
  2: ['updated', 'its class changed, its peak temperature rose by 1 K or more, an operator acknowledged or dispatched it, or its evidence became confirmed'],
  3: ['escalated', 'its class of abnormality got worse (ΔT crossed the site\'s CoA 3 threshold)'],
  4: ['cleared', 'an operator resolved it or marked it a false positive, or later flights looked and did not see it again (transient)'],
  5: ['merged', 'it was found to be the same defect as an older one: the older id stays (re-key it)'],
  6: ['webhook_disabled', 'a webhook stopped after repeated failed deliveries (no defect; an admin subscribes it again)'],
};

export async function alarmsPage(ctx, site) {
  document.title = `Alarms · ${site} · pvfleet`;
  const leave = new AbortController();
  let timer = null;
  window.addEventListener('pv:leave', () => { leave.abort(); clearTimeout(timer); }, { once: true });
  const rows = [];
  let after = 0;
  const body = el('tbody', {});
  const status = el('p', { class: 'muted', 'aria-live': 'polite', id: 'alarms-status' }, 'Loading…');
  const defectLink = (id) => (ctx.me.role === 'scada'
    ? el('code', {}, id)
    : el('a', { href: `#/sites/${seg(site)}/defects/${seg(id)}` }, id));

  fill(ctx.main,
    ctx.me.role === 'scada' ? null : el('nav', { class: 'crumbs', 'aria-label': 'Breadcrumb' },
      el('a', { href: '#/sites' }, 'Sites'), ' › ', el('a', { href: `#/sites/${seg(site)}` }, site), ' › alarms'),
    el('h1', {}, `Alarms of ${site}`),
    status,
    el('div', { class: 'scroll' }, el('table', { class: 'grid', id: 'alarms' },
      el('thead', {}, el('tr', {}, ['Seq', 'When', 'Event', 'Alarm code', 'Defect', 'CoA', 'Peak °C']
        .map((h) => el('th', { scope: 'col' }, h)))),
      body)),
    el('details', { class: 'codes' }, el('summary', {}, 'What the codes mean'),
      el('dl', {}, Object.entries(EVENTS).map(([code, [name, text]]) => [el('dt', {}, `${code} ${name}`), el('dd', {}, text)])),
      el('p', {}, 'Alarm code = class code × 10 + CoA: 12 is class 1 (hotspot_single) at CoA 2. 0: no class (a merge).')));

  function row(e) {
    const [name, text] = EVENTS[e.event_code] || [e.event, ''];
    const alarm = e.class_code
      ? `${e.alarm_code} = ${e.class} (${e.class_code}) × 10 + CoA ${e.coa}`
      : String(e.alarm_code);
    return el('tr', { class: `event-${name}` },
      el('td', { class: 'n' }, String(e.seq)), el('td', {}, when(e.at)),
      el('td', { title: text }, `${e.event_code} ${name}`), el('td', {}, alarm),
      el('td', {}, e.defect_id ? defectLink(e.defect_id)
        : el('span', { class: 'muted' }, e.payload?.webhook_id ? `webhook ${e.payload.webhook_id}` : '—')),
      el('td', {}, e.coa ? coaBadge(e.coa) : '—'),
      el('td', { class: 'n' }, num(e.temp_peak_c, 1)));
  }

  async function poll() {
    try {
      let more = true;
      while (more) {
        const { data } = await api(`/api/v1/scada/sites/${seg(site)}/alarms${query({ after_seq: after, limit: 500 })}`, { signal: leave.signal });
        for (const e of data.events) rows.unshift(e);
        rows.splice(KEEP);
        after = data.last_seq;
        more = data.more;
      }
      fill(body, rows.length ? rows.map(row) : el('tr', {}, el('td', { colspan: 7 }, 'No alarms yet.')));
      status.textContent = `Live: checked ${new Date().toLocaleTimeString()} · last sequence ${after}${rows.length >= KEEP ? ` · the newest ${KEEP} shown` : ''}`;
    } catch (e) {
      if (e.name === 'AbortError') return;
      status.textContent = `Could not read the alarms: ${e.message}. Retrying.`;
    }
    if (!leave.signal.aborted) timer = setTimeout(poll, POLL_MS);
  }
  await poll();
}
