// End-to-end test of the driftcast page in a real headless Chromium (Debian's /usr/bin/chromium),
// driven by playwright-core. Usage: node e2e.mjs http://127.0.0.1:PORT [screenshot-dir]
//
// Each check runs in order on one page (later checks build on earlier ones); a failed check is
// reported and the run goes on where it can. The last line is "e2e: N passed, N failed[, N skipped]".

import { mkdtempSync, readFileSync, rmSync, mkdirSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join, dirname, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';
import WebSocket from 'ws';

const base = (process.argv[2] || '').replace(/\/$/, '');
if (!base) {
  console.error('usage: node e2e.mjs http://127.0.0.1:PORT [screenshot-dir]');
  process.exit(2);
}
const here = dirname(fileURLToPath(import.meta.url));
const repo = resolve(here, '../..');
const shots = resolve(process.argv[3] || join(repo, 'target/browser'));
mkdirSync(shots, { recursive: true });
const drive = join(repo, 'tests/data/kitti-oxts/2011_09_26_drive_0001_sync');
const oxtsPath = `${drive}.oxts.txt`;
const timestampsPath = `${drive}.timestamps.txt`;

const results = { passed: 0, failed: 0, skipped: 0 };
async function check(name, fn) {
  const t0 = Date.now();
  try {
    const r = await fn();
    if (r === 'skip') {
      results.skipped++;
      console.log(`SKIP ${name}`);
    } else {
      results.passed++;
      console.log(`ok   ${name} (${Date.now() - t0} ms)`);
    }
  } catch (e) {
    results.failed++;
    console.log(`FAIL ${name}: ${e.stack || e}`);
  }
}
function assert(cond, msg) {
  if (!cond) throw new Error(msg);
}

// ───────────── browser ─────────────

const userDataDir = mkdtempSync(join(tmpdir(), 'driftcast-e2e-'));
const context = await chromium.launchPersistentContext(userDataDir, {
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-component-update',
    '--disable-sync', '--no-first-run', '--disable-quic'],
  viewport: { width: 1280, height: 800 },
});
const page = context.pages()[0] || (await context.newPage());
page.setDefaultTimeout(20000);

// Any console error or uncaught exception fails the run — except HTTP errors the test provokes
// on purpose (Chromium logs "Failed to load resource" for every 4xx fetch).
const expectedHttpErrors = new Set();
const consoleErrors = [];
page.on('console', (msg) => {
  if (msg.type() !== 'error') return;
  const url = msg.location()?.url || '';
  if (/Failed to load resource/.test(msg.text()) && [...expectedHttpErrors].some((p) => url.includes(p))) return;
  consoleErrors.push(`${msg.text()} @ ${url}`);
});
page.on('pageerror', (err) => consoleErrors.push(`page error: ${err.stack || err}`));

async function api(path, body) {
  const res = await fetch(base + path, body === undefined ? {} : {
    method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(body),
  });
  return { status: res.status, body: await res.json().catch(() => null) };
}

/** Pixels of a canvas (by selector) that differ from the background / match a colour. */
async function canvasStats(selector, rgb = null) {
  return page.$eval(selector, (c, rgb) => {
    const ctx = c.getContext('2d');
    const { data } = ctx.getImageData(0, 0, c.width, c.height);
    let painted = 0;
    let colour = 0;
    for (let i = 0; i < data.length; i += 4) {
      const [r, g, b, a] = [data[i], data[i + 1], data[i + 2], data[i + 3]];
      if (a > 0 && !(r > 250 && g > 250 && b > 250)) painted++;
      if (rgb && a > 200 && rgb.some((c) => Math.abs(r - c[0]) < 40 && Math.abs(g - c[1]) < 40 && Math.abs(b - c[2]) < 40)) colour++;
    }
    return { painted, colour, total: data.length / 4 };
  }, rgb);
}
// The three model colours of static/js/colors.js (lines may hide one another, so any counts).
const MODEL_RGB = [[0x00, 0x72, 0xb2], [0xd5, 0x5e, 0x00], [0x00, 0x9e, 0x73]];

// ───────────── checks ─────────────

const hasFleet = (await fetch(`${base}/v1/vehicles`).then((r) => r.status).catch(() => 0)) === 200;
if (!hasFleet) expectedHttpErrors.add('/v1/vehicles');

await check('page loads and predicts the bundled KITTI sample', async () => {
  const res = await page.goto(base + '/');
  assert(res.ok(), `GET / → ${res.status()}`);
  await page.waitForFunction(() => window.driftcast?.predictions >= 1);
  const p = await page.evaluate(() => window.driftcast.lastPrediction);
  const sample = JSON.parse(readFileSync(join(repo, 'static/samples/kitti-2011_09_26_drive_0001.json'), 'utf8'));
  const direct = await api('/v1/predictions', sample);
  assert(direct.status === 200, `direct POST → ${direct.status}`);
  // The page's request adds the form's defaults (input, confidence…), which equal the API's.
  assert(JSON.stringify(p) === JSON.stringify(direct.body), 'the page shows a different prediction from the sample request');
});

await check('every control has a label', async () => {
  const unlabelled = await page.evaluate(() => [...document.querySelectorAll('input, select, textarea, progress')]
    .filter((el) => el.type !== 'hidden' && !el.labels?.length && !el.getAttribute('aria-label') && !el.getAttribute('aria-labelledby'))
    .map((el) => el.id || el.outerHTML.slice(0, 80)));
  assert(!unlabelled.length, `unlabelled: ${unlabelled.join(', ')}`);
});

await check('keyboard reaches the form controls in order', async () => {
  await page.focus('body');
  const seen = [];
  for (let i = 0; i < 6; i++) {
    await page.keyboard.press('Tab');
    seen.push(await page.evaluate(() => document.activeElement?.id || document.activeElement?.tagName));
  }
  assert(seen.includes('source') && seen.includes('preset'), `tab order: ${seen.join(' → ')}`);
  const outline = await page.evaluate(() => getComputedStyle(document.activeElement).outlineStyle);
  assert(outline !== 'none', 'focused control has no visible outline');
});

await check('upload of the shipped KITTI drive (oxts + timestamps) draws the API\'s numbers', async () => {
  await page.selectOption('#source', 'upload');
  await page.setInputFiles('#file', oxtsPath);
  await page.setInputFiles('#timestamps', timestampsPath);
  await page.waitForFunction(() => /detected kitti_oxts/.test(document.getElementById('file-name').textContent));
  await page.click('#predict');
  await page.waitForFunction(() => window.driftcast.predictions >= 2);
  const { request, prediction } = await page.evaluate(() => ({ request: window.driftcast.lastRequest, prediction: window.driftcast.lastPrediction }));
  assert(request.trajectory.format === 'kitti_oxts', `format ${request.trajectory.format}`);
  assert(request.trajectory.data === readFileSync(oxtsPath, 'utf8'), 'uploaded data differs from the file');
  assert(request.trajectory.timestamps === readFileSync(timestampsPath, 'utf8'), 'uploaded timestamps differ from the file');
  const direct = await api('/v1/predictions', request);
  assert(direct.status === 200, `direct POST → ${direct.status}`);
  assert(JSON.stringify(prediction) === JSON.stringify(direct.body), 'page prediction differs from a direct POST of the same request');
  assert(prediction.reference && prediction.reference.x.length === prediction.step.length, 'KITTI drive has a reference track');
  const last = prediction.step.length - 1;
  // The charts hold exactly the API's numbers (sd = sqrt(var)).
  const charted = await page.evaluate(() => {
    const c = window.driftcast.charts;
    const i = c.sd.series.findIndex((s) => s.label === 'exact x');
    const j = c.mean.series.findIndex((s) => s.label === 'exact y');
    return { i, j, sd: c.sd.data[i], mean: c.mean.data[j], x: c.sd.data[0] };
  });
  assert(charted.i > 0 && charted.j > 0, 'no exact series in the charts');
  assert(charted.sd[last] === Math.sqrt(prediction.models.exact.var_x[last]), 'sd chart ≠ sqrt(var_x)');
  assert(charted.mean[last] === prediction.models.exact.mean_y[last], 'mean chart ≠ mean_y');
  assert(charted.x.length === prediction.step.length, 'chart x ≠ steps');
  const traj = await canvasStats('#trajectory-canvas');
  assert(traj.painted > 500, `trajectory canvas nearly blank (${traj.painted} px)`);
  const sd = await canvasStats('#chart-sd canvas', MODEL_RGB);
  assert(sd.colour > 100, `sd chart has no model line (${sd.colour} px of its colour)`);
  const label = await page.getAttribute('#trajectory-canvas', 'aria-label');
  assert(label.includes(`${prediction.steps} steps`) && prediction.steps === 107, `canvas label: ${label}`); // 108 frames
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: join(shots, 'desktop-1280x800.png') });
  await page.screenshot({ path: join(shots, 'desktop-1280-full.png'), fullPage: true });
});

await check('ellipses are magnified to be visible (auto) and the legend says by how much', async () => {
  const prediction = await page.evaluate(() => window.driftcast.lastPrediction);
  const magnify = Number(await page.getAttribute('#trajectory-canvas', 'data-magnify'));
  const e = prediction.models.exact.ellipse;
  const largest = Math.max(...e.semi_major);
  const xs = [...prediction.nominal.x, ...prediction.reference.x];
  const ys = [...prediction.nominal.y, ...prediction.reference.y];
  const span = Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys));
  // At true size the drive's ellipses are specks (a few cm on ~100 m): auto must enlarge them
  // to a 1-2-5 factor that puts the largest between 1.6 % and 4 % of the path's extent.
  assert(largest * 50 < span, `the sample's ellipses are not small (${largest} m on ${span} m)`);
  assert(magnify > 1 && /^[125]0*$/.test(String(magnify)), `magnification ×${magnify}`);
  const share = (magnify * largest) / span;
  assert(share > 0.016 && share <= 0.04 + 1e-12, `largest ellipse is ${(100 * share).toFixed(2)} % of the extent`);
  const legend = await page.textContent('#trajectory-legend');
  assert(legend.includes(`magnified ×${magnify} (auto)`), `legend: ${legend}`);
  await page.selectOption('#ellipse-scale', '1');
  assert((await page.getAttribute('#trajectory-canvas', 'data-magnify')) === '1', 'a chosen ×1 is kept');
  await page.selectOption('#ellipse-scale', 'auto');
});

await check('chart legends show the line style (x solid, y dashed)', async () => {
  const styles = await page.evaluate(() => {
    const u = window.driftcast.charts.sd;
    const marker = (label) => {
      const i = u.series.findIndex((s) => s.label === label);
      return getComputedStyle(u.root.querySelectorAll('.u-legend .u-series')[i].querySelector('.u-marker')).borderTopStyle;
    };
    return { x: marker('exact x'), y: marker('exact y') };
  });
  assert(styles.x === 'solid' && styles.y === 'dashed', `legend markers ${JSON.stringify(styles)}`);
});

await check('log scale toggle redraws the charts', async () => {
  await page.check('#log-scale');
  const distr = await page.evaluate(() => window.driftcast.charts.sd.scales.y.distr);
  assert(distr === 3, `sd y distr ${distr}`);
  await page.uncheck('#log-scale');
});

await check('an API error is shown next to the offending field', async () => {
  expectedHttpErrors.add('/v1/predictions');
  await page.fill('#sigma_v', '-1');
  await page.click('#predict');
  await page.waitForSelector('#sigma_v-error:not([hidden])');
  const text = await page.textContent('#sigma_v-error');
  assert(/negative/.test(text), `message: ${text}`);
  assert((await page.getAttribute('#sigma_v', 'aria-invalid')) === 'true', 'sigma_v not marked invalid');
  assert((await page.evaluate(() => document.activeElement.id)) === 'sigma_v', 'focus not moved to the field');
  assert((await page.evaluate(() => window.driftcast.predictions)) === 2, 'a failed request replaced the prediction');
  await page.selectOption('#preset', 'paper');
  await page.click('#predict');
  await page.waitForFunction(() => window.driftcast.predictions >= 3);
  assert(await page.isHidden('#sigma_v-error'), 'error message not cleared');
  expectedHttpErrors.delete('/v1/predictions');
});

await check('a 2,000-run Monte Carlo job reaches 100 % and fills the verdict table', async () => {
  await page.fill('#runs', '2000');
  await page.fill('#seed', '1');
  await page.click('#launch');
  await page.waitForFunction(() => {
    const bar = document.getElementById('mc-progress');
    return bar.value === bar.max && bar.max === 2000 && /100 %/.test(document.getElementById('mc-progress-text').textContent);
  }, null, { timeout: 120000 });
  await page.waitForFunction(() => document.querySelectorAll('#verdicts tbody tr[data-model]').length === 3);
  const job = await page.evaluate(() => window.driftcast.lastJob);
  assert(job.status === 'succeeded' && job.result.runs === 2000, `job ${job.status}`);
  assert(String(job.seed) === '1', `seed ${job.seed}`);
  const fromApi = await (await fetch(`${base}/v1/jobs/${job.id}`)).json();
  for (const [model, c] of Object.entries(fromApi.result.comparison)) {
    const cell = await page.textContent(`#verdicts tr[data-model="${model}"] td:nth-of-type(1)`);
    assert(cell === c.summary.verdict, `${model}: table says ${cell}, API ${c.summary.verdict}`);
  }
  const mean = await canvasStats('#chart-mc-mean canvas');
  assert(mean.painted > 500, 'MC mean chart blank');
  const sd = await canvasStats('#chart-mc-sd canvas', MODEL_RGB);
  assert(sd.colour > 50, `MC sd chart has no model line (${sd.colour} px)`);
  // MC line and band come from the result: sd·(1 ± 1.96/sqrt(2(R−1))).
  const band = await page.evaluate(() => {
    const u = document.getElementById('chart-mc-sd')._uplot;
    const n = u.data[0].length - 1;
    const labels = u.series.map((s) => s.label);
    const i = labels.findIndex((l) => /^Monte Carlo/.test(l));
    return { mc: u.data[i][n], hi: u.data[i + 1][n], bands: u.bands.length };
  });
  const R = 2000;
  const mcSd = Math.sqrt(fromApi.result.monte_carlo.var_x.at(-1));
  assert(Math.abs(band.mc - mcSd) < 1e-12 * mcSd, 'MC sd curve ≠ sqrt(MC var)');
  assert(Math.abs(band.hi - mcSd * (1 + 1.96 / Math.sqrt(2 * (R - 1)))) < 1e-9 * mcSd, 'sd band upper edge');
  assert(band.bands === 1, 'no band');
  const mcDistr = await page.evaluate(() => document.getElementById('chart-mc-sd')._uplot.scales.y.distr);
  assert(mcDistr === 3, `MC sd chart not on a log scale by default (distr ${mcDistr})`);
  await page.locator('.panel-mc').screenshot({ path: join(shots, 'monte-carlo.png') });
});

await check('a 10⁶-step JSON trajectory: `every` is suggested and the page stays quick', async () => {
  const n = 1_000_000;
  const v = new Array(n).fill(0.1);
  const theta = Array.from({ length: n }, (_, i) => 0.002 * Math.sin(i / 5000));
  const buffer = Buffer.from(JSON.stringify({ v, theta }));
  await page.setInputFiles('#file', { name: 'long-drive.json', mimeType: 'application/json', buffer });
  await page.waitForFunction(() => /detected json/.test(document.getElementById('file-name').textContent));
  assert((await page.inputValue('#every')) === '200', `every suggested ${await page.inputValue('#every')}`);
  const before = await page.evaluate(() => window.driftcast.predictions);
  const t0 = Date.now();
  await page.click('#predict');
  await page.waitForFunction((b) => window.driftcast.predictions > b, before, { timeout: 60000 });
  const ms = Date.now() - t0;
  const p = await page.evaluate(() => ({ steps: window.driftcast.lastPrediction.steps, reported: window.driftcast.lastPrediction.step.length }));
  assert(p.steps === n && p.reported === 5000, `steps ${p.steps}, reported ${p.reported}`);
  const traj = await canvasStats('#trajectory-canvas');
  assert(traj.painted > 500, 'trajectory canvas blank');
  console.log(`     (10⁶ steps: upload + predict + draw in ${ms} ms)`);
  assert(ms < 30000, `took ${ms} ms`);
});

await check('a running Monte Carlo job draws its partial moments live, before it ends', async () => {
  // A 20,000-step trajectory: a block of 256 runs is 5·10⁶ sample-steps, so checkpoints (and
  // their partial moments) come every ~0.75 s, while 10⁶ runs take far longer than this check,
  // which cancels the job once it has seen the band.
  const n = 20_000;
  const v = new Array(n).fill(0.5);
  const theta = Array.from({ length: n }, (_, i) => 0.003 * Math.sin(i / 700));
  await page.setInputFiles('#file', { name: 'live.json', mimeType: 'application/json', buffer: Buffer.from(JSON.stringify({ v, theta })) });
  await page.waitForFunction(() => /detected json/.test(document.getElementById('file-name').textContent));
  const before = await page.evaluate(() => window.driftcast.predictions);
  await page.click('#predict');
  await page.waitForFunction((b) => window.driftcast.predictions > b, before, { timeout: 60000 });
  await page.fill('#runs', '1000000');
  await page.fill('#seed', '3');
  const t0 = Date.now();
  await page.click('#launch');
  await page.waitForFunction(() => (document.getElementById('chart-mc-live')._uplot?.data[0].length ?? 0) >= 3, null, { timeout: 120000 });
  const firstMs = Date.now() - t0;
  const live = await page.evaluate(() => {
    const u = document.getElementById('chart-mc-live')._uplot;
    return { labels: u.series.map((s) => s.label), data: u.data, distr: u.scales.y.distr, text: document.getElementById('mc-progress-text').textContent };
  });
  assert(!/^Done/.test(live.text), `the job ended before the check: ${live.text}`);
  const [runs, sd, hi, lo] = live.data;
  assert(runs.every((r, i) => i === 0 || r > runs[i - 1]), `runs not increasing: ${runs}`);
  assert(sd.every((v, i) => v > 0 && lo[i] < v && v < hi[i]), 'band does not enclose the MC sd');
  const exact = live.labels.indexOf('exact (prediction)');
  assert(exact > 0, `no prediction line: ${live.labels}`);
  assert(live.distr === 3, 'live chart not on a log scale by default');
  const mcSd = await page.evaluate(() => document.getElementById('chart-mc-sd')._uplot?.scales.y.distr ?? null);
  console.log(`     (three live points ${firstMs} ms after launch; ${runs.at(-1)} runs drawn; final-curve chart distr ${mcSd})`);
  await page.click('#cancel');
  await page.waitForFunction(() => /cancelled/.test(document.getElementById('mc-progress-text').textContent), null, { timeout: 30000 });
});

await check('fleet panel renders the fleet API\'s vehicle shape (offline, detached table)', async () => {
  // The shape of GET /v1/vehicles and the events socket on the stream branch (VehicleView).
  const rows = await page.evaluate(async () => {
    const { FleetPanel } = await import('./js/fleet.js');
    const root = document.createElement('div');
    root.innerHTML = document.querySelector('.panel-fleet').innerHTML;
    const $ = (id) => root.querySelector(`#${id}`);
    const panel = new FleetPanel($);
    const v = (id, seq, semi, alert) => ({ vehicle_id: id, session: 's', last_seq: seq, updated_unix_ms: Date.now(), connected: seq > 2,
      moments: { model: 'exact', mean_x: 0, mean_y: 0, var_x: 1, var_y: 1, semi_major: semi, confidence: 0.95 }, ...(alert === undefined ? {} : { alert_exceeded: alert }) });
    panel.replaceAll([v('b', 2, 0.5), v('a', 7, 1.25, true)]);
    panel.upsert(v('c', 3, 0.01, false));
    panel.remove('b');
    return [...$('fleet').tBodies[0].rows].map((tr) => [...tr.cells].map((c) => c.textContent).slice(0, 5));
  });
  const want = [['a', '● yes', '7', '1.25', '⚠ radius exceeded'], ['c', '● yes', '3', '0.0100', 'ok']];
  assert(JSON.stringify(rows) === JSON.stringify(want), `rows ${JSON.stringify(rows)}`);
});

await check('fleet panel shows a vehicle streaming to /v1/stream', async () => {
  if (!hasFleet) {
    const status = await page.textContent('#fleet-status');
    assert(/no fleet API/.test(status), `fleet status without the API: ${status}`);
    console.log('     (GET /v1/vehicles is not 200 on this server: re-run after the fleet endpoints are merged)');
    return 'skip';
  }
  await page.waitForFunction(() => /Live/.test(document.getElementById('fleet-status').textContent));
  const ws = new WebSocket(`${base.replace(/^http/, 'ws')}/v1/stream`);
  const messages = [];
  await new Promise((ok, fail) => { ws.once('open', ok); ws.once('error', fail); });
  ws.on('message', (m) => messages.push(JSON.parse(m.toString())));
  ws.send(JSON.stringify({ type: 'start', vehicle_id: 'e2e-1' }));
  const t0 = Date.now();
  while (!messages.some((m) => m.type === 'started' || m.type === 'error') && Date.now() - t0 < 5000) await new Promise((r) => setTimeout(r, 50));
  assert(!messages.some((m) => m.type === 'error'), `stream error: ${JSON.stringify(messages)}`);
  for (let seq = 1; seq <= 5; seq++) ws.send(JSON.stringify({ type: 'step', seq, v: 1, theta: 0.01 }));
  await page.waitForFunction(() => {
    const row = document.querySelector('#fleet tr[data-vehicle-id="e2e-1"]');
    return row && row.cells[2].textContent === '5';
  }, null, { timeout: 15000 });
  const row = await page.$eval('#fleet tr[data-vehicle-id="e2e-1"]', (tr) => [...tr.cells].map((c) => c.textContent));
  assert(/yes/.test(row[1]), `connected cell: ${row[1]}`);
  assert(Number(row[3]) > 0, `drift radius cell: ${row[3]}`);
  await page.locator('.panel-fleet').screenshot({ path: join(shots, 'fleet.png') });
  ws.close();
});

await check('phone width (390×844): one column, no horizontal scroll', async () => {
  await page.setViewportSize({ width: 390, height: 844 });
  await page.waitForTimeout(300); // ResizeObserver redraws
  const layout = await page.evaluate(() => ({
    scroll: document.documentElement.scrollWidth,
    columns: getComputedStyle(document.querySelector('.layout')).gridTemplateColumns.split(' ').length,
  }));
  assert(layout.columns === 1, `grid has ${layout.columns} columns`);
  assert(layout.scroll <= 391, `page is ${layout.scroll} px wide`);
  const traj = await canvasStats('#trajectory-canvas');
  assert(traj.painted > 200, 'trajectory canvas blank at phone width');
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: join(shots, 'phone-390x844.png') });
  await page.screenshot({ path: join(shots, 'phone-390-full.png'), fullPage: true });
});

await check('no console errors or page errors', async () => {
  assert(!consoleErrors.length, consoleErrors.join('\n'));
});

await context.close();
rmSync(userDataDir, { recursive: true, force: true });
console.log(`screenshots in ${shots}`);
console.log(`e2e: ${results.passed} passed, ${results.failed} failed${results.skipped ? `, ${results.skipped} skipped` : ''}`);
process.exit(results.failed ? 1 : 0);
