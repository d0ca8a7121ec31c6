// The pvfleet O&M console: a one-page app over the REST API, no framework and no build
// step. Routes live in the fragment (#/sites, #/sites/S, #/sites/S/defects/D,
// #/sites/S/alarms, #/sites/S/inspections, #/sites/S/inspections/A/compare/B); a `#token=` fragment is taken once, kept in sessionStorage and
// removed from the address bar.

import { api, ApiError, clearToken, setToken, token } from './api.js';
import { el, fill, problemBox } from './ui.js';
import { sitesPage } from './sites.js';
import { sitePage } from './site.js';
import { defectPage } from './defect.js';
import { alarmsPage } from './alarms.js';
import { comparePage, inspectionsPage } from './inspections.js';

const main = document.getElementById('main');

/** Who the token is (`GET /api/v1/me`), once per token. */
let me = null;

function takeTokenFromFragment() {
  const m = location.hash.match(/^#token=([^&]+)(?:&next=(.*))?$/);
  if (!m) return;
  setToken(decodeURIComponent(m[1]));
  me = null;
  const next = m[2] ? decodeURIComponent(m[2]) : '#/sites';
  // The token leaves the address bar (and the history) before anything else runs.
  history.replaceState(null, '', `${location.pathname}${next}`);
}

function loginPage(message) {
  document.getElementById('who').textContent = '';
  fill(document.getElementById('nav'));
  const input = el('input', {
    id: 'token', type: 'password', autocomplete: 'off', spellcheck: 'false', required: true,
    placeholder: 'pvf_…', 'aria-describedby': 'token-help',
  });
  const form = el('form', { class: 'login', onsubmit: (e) => {
    e.preventDefault();
    setToken(input.value);
    me = null;
    route();
  } },
  el('h1', {}, 'pvfleet console'),
  message ? el('div', { class: 'problem', role: 'alert', id: 'login-error' }, message) : null,
  el('label', { for: 'token' }, 'Access token'),
  input,
  el('p', { id: 'token-help', class: 'help' },
    'A viewer, operator or SCADA token from your administrator (pvfleet token create). ',
    'It is kept for this browser tab only.'),
  el('button', { type: 'submit', class: 'primary' }, 'Open'));
  fill(main, form);
  input.focus();
}

function shell(identity) {
  const nav = document.getElementById('nav');
  const links = [];
  if (identity.role !== 'scada') links.push(el('a', { href: '#/sites' }, 'Sites'));
  fill(nav, links);
  document.getElementById('who').textContent = `token ${identity.token_id} · ${identity.role}`;
}

async function whoAmI() {
  if (!me) me = (await api('/api/v1/me')).data;
  return me;
}

async function route() {
  takeTokenFromFragment();
  if (!token()) return loginPage();
  let identity;
  try {
    identity = await whoAmI();
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) {
      clearToken();
      return loginPage(`This token was not accepted: ${e.message}. Enter a valid token.`);
    }
    return fill(main, problemBox(e));
  }
  if (identity.role === 'ingest') {
    clearToken();
    me = null;
    return loginPage('This is a UAV\'s ingest token: it can send reports but not read them. Use a viewer, operator or SCADA token.');
  }
  shell(identity);
  const path = location.hash.replace(/^#/, '') || '/sites';
  const parts = path.split('/').filter(Boolean).map(decodeURIComponent);
  const ctx = { main, me: identity, canWork: identity.role === 'operator' || identity.role === 'admin' };
  try {
    if (identity.role === 'scada') {
      // SCADA tokens read alarms only.
      const site = parts[0] === 'sites' && parts[1] ? parts[1] : identity.site_ids[0];
      if (!site) return fill(main, el('p', {}, 'This SCADA token is bound to no site.'));
      if (parts[2] !== 'alarms' || parts[1] !== site) {
        history.replaceState(null, '', `#/sites/${encodeURIComponent(site)}/alarms`);
      }
      return await alarmsPage(ctx, site);
    }
    if (parts[0] !== 'sites') return await sitesPage(ctx);
    if (parts.length === 1) return await sitesPage(ctx);
    if (parts.length === 2) return await sitePage(ctx, parts[1]);
    if (parts[2] === 'alarms') return await alarmsPage(ctx, parts[1]);
    if (parts[2] === 'inspections' && parts[4] === 'compare' && parts[3] && parts[5]) {
      return await comparePage(ctx, parts[1], parts[3], parts[5]);
    }
    if (parts[2] === 'inspections') return await inspectionsPage(ctx, parts[1]);
    if (parts[2] === 'defects' && parts[3]) return await defectPage(ctx, parts[1], parts[3]);
    return await sitesPage(ctx);
  } catch (e) {
    if (e.name === 'AbortError') return undefined;
    if (e instanceof ApiError && e.status === 401) {
      clearToken();
      me = null;
      return loginPage(`The token is no longer accepted: ${e.message}`);
    }
    return fill(main, problemBox(e));
  }
}

document.getElementById('signout').addEventListener('click', () => {
  clearToken();
  me = null;
  location.hash = '#/sites';
  loginPage('Signed out.');
});

window.addEventListener('hashchange', () => {
  // Leaving a page stops its timers and requests.
  window.dispatchEvent(new Event('pv:leave'));
  route();
});
route();
