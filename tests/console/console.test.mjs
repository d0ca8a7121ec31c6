// The O&M console in a real browser: the system's headless Chromium driven by
// puppeteer-core (no browser download), against a running pvfleet with a site of data.
//
// Environment: CONSOLE_URL (http://127.0.0.1:PORT), SITE, and tokens ADMIN_TOKEN,
// OPERATOR_TOKEN, VIEWER_TOKEN, SCADA_TOKEN of that site; CHROMIUM (default
// /usr/bin/chromium); SCREENSHOTS (a folder: save a picture of each page there); LABEL
// (which store, for the messages).
//
// It checks, failing with a reason: an invalid token gets a clear message; the token
// fragment leaves the address bar; the sites page lists the site; the map shows as many
// defects as the API has; a filter narrows the map and the table to what the API answers
// for it; a viewer sees no workflow buttons; an operator's button changes the defect
// through the API (status, audit trail, alarm journal); a stale change is refused and the
// page reloads; the inspections list, and two compared on the map with the API's counts; a
// SCADA token reaches the alarms only; no console errors; no request leaves 127.0.0.1.

import puppeteer from 'puppeteer-core';
import { mkdirSync } from 'node:fs';
import assert from 'node:assert/strict';

const base = process.env.CONSOLE_URL;
const site = process.env.SITE;
const label = process.env.LABEL || 'console';
const tokens = {
  admin: process.env.ADMIN_TOKEN,
  operator: process.env.OPERATOR_TOKEN,
  viewer: process.env.VIEWER_TOKEN,
  scada: process.env.SCADA_TOKEN,
};
for (const [k, v] of Object.entries({ CONSOLE_URL: base, SITE: site, ...tokens })) {
  if (!v) throw new Error(`${k} is not set`);
}
const shots = process.env.SCREENSHOTS;
if (shots) mkdirSync(shots, { recursive: true });

/** The API as the test itself reads it (the truth the page is compared with). */
async function api(path, { method = 'GET', token = tokens.admin, json } = {}) {
  const r = await fetch(`${base}${path}`, {
    method,
    headers: { Authorization: `Bearer ${token}`, ...(json ? { 'Content-Type': 'application/json' } : {}) },
    body: json ? JSON.stringify(json) : undefined,
  });
  const body = r.status === 204 ? null : await r.json();
  if (!r.ok) throw new Error(`${method} ${path}: ${r.status} ${JSON.stringify(body)}`);
  return { body, etag: r.headers.get('etag') };
}

const enc = encodeURIComponent;
const problems = [];
const browser = await puppeteer.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--disable-dev-shm-usage', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  defaultViewport: { width: 1440, height: 900 },
});

/**
 * A page that records what goes wrong. Chromium logs every refused request as a console
 * error; `expected` names the statuses this page's checks provoke on purpose (a bad
 * token's 401, a stale change's 412).
 */
async function newPage(name, expected = []) {
  const page = await browser.newPage();
  page.on('console', (m) => {
    if (m.type() !== 'error') return;
    const status = m.text().match(/status of (\d{3})/);
    if (status && expected.includes(Number(status[1]))) return;
    problems.push(`${name}: console error: ${m.text()}`);
  });
  page.on('pageerror', (e) => problems.push(`${name}: page error: ${e.message}`));
  page.on('request', (r) => {
    const u = new URL(r.url());
    if (!['data:', 'blob:'].includes(u.protocol) && u.hostname !== '127.0.0.1') {
      problems.push(`${name}: a request left 127.0.0.1: ${r.url()}`);
    }
  });
  page.on('requestfailed', (r) => {
    // Leaving a page cancels its requests; anything else failing is a problem.
    if (r.failure()?.errorText !== 'net::ERR_ABORTED') problems.push(`${name}: request failed: ${r.url()} ${r.failure()?.errorText}`);
  });
  return page;
}

async function shot(page, name) {
  if (shots) await page.screenshot({ path: `${shots}/console-${name}.png` });
}

async function text(page, selector) {
  await page.waitForSelector(selector, { timeout: 20000 });
  return page.$eval(selector, (e) => e.textContent);
}

/** Waits until the map has drawn `n` defects (its count line says so). */
async function mapCount(page) {
  await page.waitForFunction(() => /^[\d,.\s ]+ defects on the map/.test(document.getElementById('map-count')?.textContent || ''), { timeout: 30000 });
  const t = await text(page, '#map-count');
  return Number(t.split(' defects')[0].replace(/[^\d]/g, ''));
}

let step = '';
try {
  // 1. An invalid token: a clear message, no data.
  step = 'invalid token';
  let page = await newPage('login', [401]);
  await page.goto(`${base}/`, { waitUntil: 'networkidle0' });
  assert.ok(page.url().startsWith(`${base}/console/`), `/ sends to the console, got ${page.url()}`);
  await page.goto(`${base}/console/#token=pvf_bogus_token`, { waitUntil: 'networkidle0' });
  const refused = await text(page, '#login-error');
  assert.match(refused, /not accepted/, refused);
  assert.ok(!page.url().includes('pvf_bogus'), 'the token fragment leaves the address bar');
  await shot(page, 'login');
  await page.close();

  // 2. The sites page (viewer).
  step = 'sites page';
  page = await newPage('viewer');
  await page.goto(`${base}/console/#token=${enc(tokens.viewer)}`, { waitUntil: 'networkidle0' });
  assert.ok(!page.url().includes(tokens.viewer), 'the token leaves the address bar');
  await page.waitForSelector('#sites tbody tr');
  const sitesText = await text(page, '#sites');
  assert.ok(sitesText.includes(site), `the sites page lists ${site}`);
  await shot(page, 'sites');

  // 3. The site map holds every defect the API has.
  step = 'site map';
  const all = await api(`/api/v1/sites/${enc(site)}/map/points`);
  await page.goto(`${base}/console/#/sites/${enc(site)}`, { waitUntil: 'networkidle0' });
  const n = await mapCount(page);
  assert.equal(n, all.body.rows.length, 'the map shows every defect');
  assert.ok(n > 0, 'the site has defects');
  await page.waitForSelector('#worklist tbody tr.row');
  await shot(page, 'site');

  // 4. A filter narrows the map and the table to what the API answers for it.
  step = 'filter';
  const safety = await api(`/api/v1/sites/${enc(site)}/map/points?severity=3`);
  await page.select('#f-severity', '3');
  await page.waitForFunction((want) => (document.getElementById('map-count')?.textContent || '').startsWith(`${want.toLocaleString()} defects`), { timeout: 20000 }, safety.body.rows.length);
  assert.ok(safety.body.rows.length < n, 'CoA 3 is a part of the list');
  await page.waitForFunction(() => {
    const rows = [...document.querySelectorAll('#worklist tbody tr')];
    return rows.length > 0 && rows.every((r) => r.classList.contains('row') ? r.querySelector('.coa3') : /No defect/.test(r.textContent));
  }, { timeout: 20000 });
  const tableIds = await page.$$eval('#worklist tbody tr.row', (rows) => rows.map((r) => r.dataset.id));
  const safetyIds = new Set(safety.body.rows.map((r) => r[0]));
  for (const id of tableIds) assert.ok(safetyIds.has(id), `table row ${id} is CoA 3`);
  // Back to every defect.
  await page.select('#f-severity', '');
  await page.waitForFunction((want) => (document.getElementById('map-count')?.textContent || '').startsWith(`${want.toLocaleString()} defects`), { timeout: 20000 }, n);

  // The exports of the current filters (fetched with the token, saved from memory).
  step = 'exports';
  for (const name of ['CSV', 'Google Earth network link']) {
    const [button] = await page.$$(`xpath/.//div[contains(@class, "exports")]//button[normalize-space(.) = "${name}"]`);
    assert.ok(button, `an export button ${name}`);
    await button.click();
    await page.waitForFunction((n) => (document.getElementById('toast')?.textContent || '').startsWith(`${n} saved`), { timeout: 20000 }, name);
  }

  // The worklist pages by the API's cursor: page 2 holds other defects.
  step = 'paging';
  await page.waitForSelector('#worklist tbody tr.row');
  const page1 = await page.$$eval('#worklist tbody tr.row', (rows) => rows.map((r) => r.dataset.id));
  if (page1.length === 50) {
    const [next] = await page.$$('xpath/.//button[contains(., "Next")]');
    await next.click();
    await page.waitForFunction((first) => {
      const r = document.querySelector('#worklist tbody tr.row');
      return r && r.dataset.id !== first;
    }, { timeout: 20000 }, page1[0]);
    const page2 = await page.$$eval('#worklist tbody tr.row', (rows) => rows.map((r) => r.dataset.id));
    for (const id of page2) assert.ok(!page1.includes(id), `page 2 repeats ${id}`);
    const [prev] = await page.$$('xpath/.//button[contains(., "Previous")]');
    await prev.click();
    await page.waitForFunction((first) => document.querySelector('#worklist tbody tr.row')?.dataset.id === first, { timeout: 20000 }, page1[0]);
  }

  // 5. A viewer's defect page: no workflow buttons.
  step = 'viewer defect';
  const first = await page.$eval('#worklist tbody tr.row', (r) => r.dataset.id);
  await page.focus('#worklist tbody tr.row');
  await page.keyboard.press('Enter');
  await page.waitForSelector('#sightings');
  assert.equal(await page.$('.actions button'), null, 'a viewer sees no workflow buttons');
  await page.close();

  // 6. An operator's button changes the defect through the API, into the audit trail.
  step = 'operator change';
  const list = await api(`/api/v1/sites/${enc(site)}/defects?status=open&evidence=confirmed,probable&limit=2`);
  assert.ok(list.body.defects.length >= 2, 'two open defects to work on');
  const [target, other] = list.body.defects.map((d) => d.defect_id);
  const seqBefore = (await api(`/api/v1/sites/${enc(site)}`)).body.last_alarm_seq;
  page = await newPage('operator', [409, 412]);
  await page.goto(`${base}/console/#token=${enc(tokens.operator)}&next=${enc(`#/sites/${enc(site)}/defects/${enc(target)}`)}`, { waitUntil: 'networkidle0' });
  await page.waitForSelector('.actions button[data-status="acknowledged"]');
  await shot(page, 'defect');
  await page.type('#comment', 'Checked from the console test: string 12 ✓');
  await page.click('.actions button[data-status="acknowledged"]');
  await page.waitForFunction(() => document.getElementById('status')?.textContent === 'acknowledged', { timeout: 20000 });
  const after = (await api(`/api/v1/sites/${enc(site)}/defects/${enc(target)}`)).body;
  assert.equal(after.status, 'acknowledged');
  const last = after.status_history[after.status_history.length - 1];
  assert.equal(last.to, 'acknowledged');
  assert.equal(last.comment, 'Checked from the console test: string 12 ✓');
  const journal = await api(`/api/v1/scada/sites/${enc(site)}/alarms?after_seq=${seqBefore}`);
  assert.ok(journal.body.events.some((e) => e.defect_id === target && e.event === 'updated'), 'the change is in the alarm journal');
  assert.ok((await text(page, '#history')).includes('string 12 ✓'), 'the page shows the audit trail');

  // 7. A stale change: someone else dispatches the defect after the page read it.
  step = 'stale change';
  await page.goto(`${base}/console/#/sites/${enc(site)}/defects/${enc(other)}`, { waitUntil: 'networkidle0' });
  await page.waitForSelector('.actions button[data-status="acknowledged"]');
  await api(`/api/v1/sites/${enc(site)}/defects/${enc(other)}`, { method: 'PATCH', token: tokens.operator, json: { status: 'dispatched', comment: 'by someone else' } });
  await page.click('.actions button[data-status="acknowledged"]');
  await page.waitForFunction(() => /Someone changed this defect/.test(document.getElementById('toast')?.textContent || ''), { timeout: 20000 });
  await page.waitForFunction(() => document.getElementById('status')?.textContent === 'dispatched', { timeout: 20000 });
  assert.equal((await api(`/api/v1/sites/${enc(site)}/defects/${enc(other)}`)).body.status, 'dispatched', 'the stale change did not land');

  // 8. The alarms page, live.
  step = 'alarms';
  await page.goto(`${base}/console/#/sites/${enc(site)}/alarms`, { waitUntil: 'networkidle0' });
  await page.waitForSelector('#alarms tbody tr.event-updated');
  await shot(page, 'alarms');
  await page.close();

  // 8b. The inspections, and two of them compared on the map: the page's counts are the
  // API's, the map draws the ticked changes, and ticking persisting adds exactly those.
  step = 'inspections';
  page = await newPage('inspections');
  await page.goto(`${base}/console/#token=${enc(tokens.viewer)}&next=${enc(`#/sites/${enc(site)}/inspections`)}`, { waitUntil: 'networkidle0' });
  await page.waitForSelector('#inspections tbody tr');
  const inspections = (await api(`/api/v1/sites/${enc(site)}/inspections`)).body.inspections;
  const listed = await page.$$eval('#inspections tbody tr', (rows) => rows.length);
  assert.equal(listed, inspections.length, 'one row per inspection');
  assert.ok(inspections.length >= 2, `the site has two inspections to compare (${inspections.length})`);
  await shot(page, 'inspections');
  await page.click('#compare-form button[type="submit"]');
  const [ia, ib] = [inspections[inspections.length - 2].inspection_id, inspections[inspections.length - 1].inspection_id];
  await page.waitForFunction(() => /defects on the map/.test(document.getElementById('map-count')?.textContent || ''), { timeout: 30000 });
  assert.ok(page.url().endsWith(`#/sites/${enc(site)}/inspections/${enc(ia)}/compare/${enc(ib)}`), `the compare page, got ${page.url()}`);
  const cmp = (await api(`/api/v1/sites/${enc(site)}/inspections/${enc(ia)}/compare/${enc(ib)}`)).body;
  const legend = await page.$$eval('#change-legend label', (ls) => ls.map((l) => [l.querySelector('input').dataset.change, Number(l.querySelector('strong').textContent)]));
  assert.deepEqual(Object.fromEntries(legend), cmp.counts, 'the legend counts are the API\'s');
  const drawnCount = async () => Number((await text(page, '#map-count')).split(' of ')[0].replace(/[^\d]/g, ''));
  const notPersisting = cmp.defects.filter((d) => d.change !== 'persisting').length;
  assert.equal(await drawnCount(), notPersisting, 'persisting hidden at first');
  await page.click('#change-legend input[data-change="persisting"]');
  await page.waitForFunction((n) => document.getElementById('map-count').textContent.startsWith(n.toLocaleString()), { timeout: 20000 }, cmp.defects.length);
  assert.equal(await drawnCount(), cmp.defects.length, 'every defect with persisting ticked');
  await shot(page, 'compare');
  await page.close();

  // 9. A SCADA token reaches the alarms, and nothing else.
  step = 'scada';
  page = await newPage('scada');
  await page.goto(`${base}/console/#token=${enc(tokens.scada)}`, { waitUntil: 'networkidle0' });
  await page.waitForSelector('#alarms tbody tr');
  assert.ok(page.url().endsWith(`#/sites/${enc(site)}/alarms`), `scada lands on the alarms, got ${page.url()}`);
  assert.equal(await page.$('#nav a'), null, 'scada has no Sites link');
  await page.goto(`${base}/console/#/sites/${enc(site)}`, { waitUntil: 'networkidle0' });
  await page.waitForSelector('#alarms');
  await page.close();

  // 10. Tablet width: the page reflows (no horizontal scroll of the body).
  step = 'tablet';
  page = await newPage('tablet');
  await page.setViewport({ width: 820, height: 1180 });
  await page.goto(`${base}/console/#token=${enc(tokens.viewer)}&next=${enc(`#/sites/${enc(site)}`)}`, { waitUntil: 'networkidle0' });
  await mapCount(page);
  const overflow = await page.evaluate(() => document.documentElement.scrollWidth - document.documentElement.clientWidth);
  assert.ok(overflow <= 1, `the page fits a tablet (overflows by ${overflow} px)`);
  await shot(page, 'tablet');
  await page.close();
} catch (e) {
  problems.push(`${step}: ${e.message}`);
} finally {
  await browser.close();
}

if (problems.length) {
  console.error(`console test (${label}) FAILED:\n  ${problems.join('\n  ')}`);
  process.exit(1);
}
console.log(`console test (${label}): every check passed`);
