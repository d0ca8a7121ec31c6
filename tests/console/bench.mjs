// The console's site map in headless Chromium, timed (run through scripts/bench/console):
// for sites of 1,000 / 10,000 / 100,000 defects, each run in a fresh browser context (no
// cache: a first visit), the first contentful paint, the time until the map has drawn
// every defect and the worklist's first page is in (interactive: `pv-site-interactive`),
// the points request, and a worklist page fetched by the Next button. The anchor, in the
// same page and run: fetching and parsing the site's GeoJSON export, what a map without
// the compact endpoint would need before drawing anything.
//
// Environment: CONSOLE_URL, ADMIN_TOKEN (it also seeds the sites: SITES=C1K:1000,…, with
// INGEST_TOKEN_<SITE> tokens of UAV B1), RUNS (default 3), CHROMIUM.

import puppeteer from 'puppeteer-core';

const base = process.env.CONSOLE_URL;
const admin = process.env.ADMIN_TOKEN;
const runs = Number(process.env.RUNS || 3);
const sites = (process.env.SITES || 'C1K:1000,C10K:10000,C100K:100000').split(',').map((s) => {
  const [id, n] = s.split(':');
  return { id, n: Number(n) };
});

/** A report of `count` detections on a grid 4 m apart (each its own defect), from `first`. */
function report(site, i, first, count) {
  const lat0 = 49.4;
  const lon0 = 26.9;
  const mLat = 1 / 111320;
  const mLon = 1 / (111320 * Math.cos((lat0 * Math.PI) / 180));
  const cols = 400;
  const classes = ['hotspot_single', 'hotspot_multi', 'junction_box_heat', 'soiling', 'shading'];
  const detections = [];
  for (let k = first; k < first + count; k++) {
    const lat = lat0 + Math.floor(k / cols) * 4 * mLat;
    const lon = lon0 + (k % cols) * 4 * mLon;
    const d = 0.4;
    detections.push({
      id: `d${k}`, class: classes[k % classes.length], conf: 0.6 + (k % 40) / 100,
      temp_C: 40 + (k % 50), ref_temp_C: 35,
      centroid_wgs84: [lat, lon],
      polygon_wgs84: [[lat - d * mLat, lon - d * mLon], [lat - d * mLat, lon + d * mLon], [lat + d * mLat, lon + d * mLon], [lat + d * mLat, lon - d * mLon]],
    });
  }
  return { report_id: `${site}-${i}`, site_id: site, uav: 'B1', flight_id: `${site}-F1`, ts_utc: new Date().toISOString(), detections };
}

async function seed(site, n, ingest) {
  const per = 2000;
  for (let first = 0, i = 0; first < n; first += per, i++) {
    const r = await fetch(`${base}/api/v1/reports`, {
      method: 'POST',
      headers: { Authorization: `Bearer ${ingest}`, 'Content-Type': 'application/json' },
      body: JSON.stringify(report(site, i, first, Math.min(per, n - first))),
    });
    if (r.status !== 201 && r.status !== 200) throw new Error(`seeding ${site}: ${r.status} ${await r.text()}`);
  }
}

function median(xs) {
  const s = [...xs].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

const fmt = (xs) => `${(median(xs) / 1000).toFixed(2)} s (${(Math.min(...xs) / 1000).toFixed(2)}–${(Math.max(...xs) / 1000).toFixed(2)})`;
const fmtMs = (xs) => `${median(xs).toFixed(0)} ms (${Math.min(...xs).toFixed(0)}–${Math.max(...xs).toFixed(0)})`;

for (const s of sites) {
  const token = process.env[`INGEST_TOKEN_${s.id}`];
  const t = Date.now();
  await seed(s.id, s.n, token);
  console.error(`seeded ${s.id}: ${s.n} defects in ${((Date.now() - t) / 1000).toFixed(1)} s`);
}

if (process.env.SEED_ONLY) process.exit(0);

const browser = await puppeteer.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: ['--no-sandbox', '--disable-gpu', '--disable-dev-shm-usage'],
  defaultViewport: { width: 1440, height: 900 },
});
const rows = [];
for (const s of sites) {
  const m = { fcp: [], interactive: [], points: [], page: [], geojson: [] };
  let drawn = 0;
  for (let r = 0; r < runs; r++) {
    const ctx = await browser.createBrowserContext();
    const page = await ctx.newPage();
    await page.goto(`${base}/console/#token=${encodeURIComponent(admin)}&next=${encodeURIComponent(`#/sites/${s.id}`)}`);
    await page.waitForFunction(() => performance.getEntriesByName('pv-site-interactive').length > 0, { timeout: 120000, polling: 50 });
    const t = await page.evaluate(() => ({
      fcp: performance.getEntriesByName('first-contentful-paint')[0]?.startTime,
      interactive: performance.getEntriesByName('pv-site-interactive')[0].startTime,
      points: performance.getEntriesByName('pv-points')[0].duration,
      count: document.getElementById('map-count').textContent,
    }));
    drawn = Number(t.count.split(' defects')[0].replace(/[^\d]/g, ''));
    m.fcp.push(t.fcp);
    m.interactive.push(t.interactive);
    m.points.push(t.points);
    // A worklist page by the Next button.
    const [next] = await page.$$('xpath/.//button[contains(., "Next")]');
    if (next) {
      const before = await page.evaluate(() => performance.getEntriesByName('pv-table-page').length);
      await next.click();
      await page.waitForFunction((b) => performance.getEntriesByName('pv-table-page').length > b, { timeout: 30000, polling: 20 }, before);
      m.page.push(await page.evaluate(() => {
        const e = performance.getEntriesByName('pv-table-page');
        return e[e.length - 1].duration;
      }));
    }
    // The anchor: the GeoJSON export fetched and parsed in the same page.
    m.geojson.push(await page.evaluate(async (site, token) => {
      const t0 = performance.now();
      const r = await fetch(`/api/v1/sites/${site}/defects.geojson`, { headers: { Authorization: `Bearer ${token}` } });
      const fc = await r.json();
      if (!fc.features) throw new Error('no features');
      return performance.now() - t0;
    }, s.id, admin));
    await ctx.close();
  }
  if (drawn !== s.n) throw new Error(`${s.id}: the map drew ${drawn} of ${s.n} defects`);
  rows.push(`| ${s.n.toLocaleString('en')} | ${fmt(m.fcp)} | **${fmt(m.interactive)}** | ${fmt(m.points)} | ${m.page.length ? fmtMs(m.page) : '–'} | ${fmt(m.geojson)} | ${(median(m.geojson) / median(m.points)).toFixed(1)}× |`);
}
await browser.close();
console.log(`Runs per size: ${runs} (median, min–max), each in a fresh browser context (no cache).\n`);
console.log('| defects | first contentful paint | interactive (map drawn, worklist in) | points request | worklist page (Next) | anchor: GeoJSON fetch + parse | anchor ÷ points |');
console.log('|---:|---:|---:|---:|---:|---:|---:|');
for (const r of rows) console.log(r);
