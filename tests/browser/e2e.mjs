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

await check('page loads, offers the samples the server has and predicts the default (synthetic) one', async () => {
  const res = await page.goto(base + '/');
  assert(res.ok(), `GET / → ${res.status()}`);
  await page.waitForFunction(() => window.driftcast?.predictions >= 1);
  const index = await api('/samples/index.json');
  assert(index.status === 200 && Array.isArray(index.body.samples), `samples index → ${index.status}`);
  const offered = await page.$$eval('#source option', (os) => os.map((o) => o.value));
  const kitti = index.body.samples.includes('samples/kitti-2011_09_26_drive_0001.json');
  assert(offered.includes('sample-kitti') === kitti, `KITTI sample offered: ${offered.includes('sample-kitti')}, on the server: ${kitti}`);
  assert(offered[0] === 'sample-synthetic' && (await page.inputValue('#source')) === 'sample-synthetic', `menu ${offered}`);
  const p = await page.evaluate(() => window.driftcast.lastPrediction);
  const sample = JSON.parse(readFileSync(join(repo, 'static/samples/synthetic-route.json'), 'utf8'));
  const direct = await api('/v1/predictions', sample);
  assert(direct.status === 200, `direct POST → ${direct.status}`);
  // The page's request adds the form's defaults (input, confidence…), which equal the API's.
  assert(JSON.stringify(p) === JSON.stringify(direct.body), 'the page shows a different prediction from the sample request');
  assert(p.steps === 1000 && !p.reference, `synthetic sample: ${p.steps} steps, reference ${!!p.reference}`);
});

await check('the first prediction shows visible ellipses and says the magnification', async () => {
  const magnify = Number(await page.getAttribute('#trajectory-canvas', 'data-magnify'));
  const px = Number(await page.getAttribute('#trajectory-canvas', 'data-largest-ellipse-px'));
  const legend = await page.textContent('#trajectory-legend');
  assert(magnify >= 1 && /^[125]0*$/.test(String(magnify)), `magnification ×${magnify}`);
  assert(legend.includes(`×${magnify}`) && legend.includes('(auto)'), `legend does not say the factor: ${legend}`);
  // The largest ellipse's drawn semi-major axis, recomputed from the API's numbers and the
  // canvas's metres-to-pixels scale, must be several pixels, not a speck.
  const { largest, scale } = await page.evaluate(() => {
    const e = window.driftcast.lastPrediction.models.exact.ellipse;
    return { largest: Math.max(...e.semi_major), scale: window.driftcast.plot.scale };
  });
  assert(Math.abs(px - largest * magnify * scale) < 0.1, `drawn ${px} px ≠ ${largest} m × ${magnify} × ${scale} px/m`);
  assert(px >= 8, `largest ellipse is ${px} px`);
  console.log(`     (largest ellipse ${px} px at ×${magnify}; true size ${(largest * scale).toFixed(2)} px)`);
  const noRef = await page.textContent('#honesty-status');
  assert(/no reference track/.test(noRef), `honesty panel without a reference: ${noRef}`);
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
  // The synthetic sample loaded first wrote its own initial heading (3.697077) into the form;
  // the upload must be predicted from the file's heading, as the CLI and the API do (issue 27).
  assert(request.initial_heading === undefined, `the upload sent the sample's initial heading ${request.initial_heading}`);
  const own = await api('/v1/predictions', { trajectory: request.trajectory, every: request.every });
  assert(own.status === 200, `POST of the bare file → ${own.status}`);
  assert(prediction.settings.initial_heading === own.body.settings.initial_heading,
    `heading ${prediction.settings.initial_heading}, the file's own ${own.body.settings.initial_heading}`);
  assert(JSON.stringify(prediction.nominal) === JSON.stringify(own.body.nominal), 'the upload\'s path is rotated away from the file\'s own');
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
  // The reference is named by its kind: a KITTI OXTS track is GPS (settings.source.format).
  assert(prediction.settings.source.format === 'kitti_oxts', `format read: ${prediction.settings.source.format}`);
  const legend = await page.textContent('#trajectory-legend');
  assert(legend.includes('reference track (GPS), dashed'), `legend: ${legend}`);
  const swatch = await page.$eval('#trajectory-legend li:nth-child(2) .swatch', (el) => getComputedStyle(el).borderTopStyle);
  assert(swatch === 'dashed', `reference swatch ${swatch}`);
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: join(shots, 'desktop-1280x800.png') });
  await page.screenshot({ path: join(shots, 'desktop-1280-full.png'), fullPage: true });
});

await check('the honesty panel shows coverage against window length for each model, with bounds', async () => {
  await page.waitForFunction(() => window.driftcast.evaluations >= 1 && window.driftcast.lastEvaluation.request.trajectories[0].format === 'kitti_oxts', null, { timeout: 60000 });
  const { request, report } = await page.evaluate(() => window.driftcast.lastEvaluation);
  assert(request.trajectories[0].data === readFileSync(oxtsPath, 'utf8'), 'evaluated another trajectory than the upload');
  const direct = await api('/v1/evaluations', request);
  assert(direct.status === 200, `direct POST /v1/evaluations → ${direct.status}`);
  assert(JSON.stringify(direct.body) === JSON.stringify(report), 'the page shows another report than a direct POST');
  const models = Object.keys(report.models);
  assert(models.length === 3, `models ${models}`);
  const rows = await page.$$eval('#honesty-table tbody tr[data-model]', (trs) => trs.map((tr) => ({
    model: tr.dataset.model, length: Number(tr.dataset.length), cells: [...tr.cells].map((c) => c.textContent) })));
  for (const model of models) {
    const used = report.models[model].filter((r) => r.count > 0);
    assert(used.length >= 2, `${model}: windows at ${used.length} lengths`);
    for (const r of used) {
      const c = r.coverage.find((x) => x.level === 0.95);
      const row = rows.find((x) => x.model === model && x.length === r.length_s);
      const want = `${c.inside}/${r.count} = ${(100 * c.fraction).toFixed(0)} % [${(100 * c.ci95[0]).toFixed(0)} %, ${(100 * c.ci95[1]).toFixed(0)} %]`;
      assert(row && row.cells[3] === want, `${model} ${r.length_s} s: table ${row?.cells[3]}, API ${want}`);
    }
  }
  const chart = await page.evaluate(() => {
    const u = document.getElementById('chart-honesty')._uplot;
    return { labels: u.series.map((s) => s.label), data: u.data, bands: u.bands.length, xdistr: u.scales.x.distr };
  });
  for (const model of models) {
    const i = chart.labels.indexOf(`${model} coverage`);
    assert(i > 0, `no coverage series for ${model}: ${chart.labels}`);
    const want = request.window_lengths_s.map((L) => {
      const r = report.models[model].find((x) => x.length_s === L);
      return r?.count ? 100 * r.coverage.find((x) => x.level === 0.95).fraction : null;
    });
    assert(JSON.stringify(chart.data[i]) === JSON.stringify(want), `${model}: charted ${chart.data[i]}, API ${want}`);
    const hi = chart.data[i + 1];
    const lo = chart.data[i + 2];
    assert(want.every((v, k) => v == null || (lo[k] <= v && v <= hi[k])), `${model}: bounds do not enclose the coverage`);
  }
  assert(chart.bands === 1 + models.length, `bands ${chart.bands}`);
  // GPS against odometry: nothing to warn about.
  assert(!report.warnings && await page.$eval('#honesty-warnings', (el) => el.hidden), `warnings on a KITTI drive: ${report.warnings}`);
  const canvas = await canvasStats('#chart-honesty canvas', MODEL_RGB);
  assert(canvas.colour > 50, `honesty chart has no model line (${canvas.colour} px)`);
  await page.locator('.panel-honesty').screenshot({ path: join(shots, 'honesty.png') });
});

await check('"download CSV" and "download PNG" save the plotted numbers and the drawn chart', async () => {
  const prediction = await page.evaluate(() => window.driftcast.lastPrediction);
  const save = async (selector) => {
    const [download] = await Promise.all([page.waitForEvent('download'), page.click(selector)]);
    return { name: download.suggestedFilename(), bytes: readFileSync(await download.path()) };
  };
  // The sd chart: one column per model and axis, in metres, the exact model's last.
  const csv = await save('#chart-sd .downloads button:has-text("download CSV")');
  const lines = csv.bytes.toString('utf8').trim().split('\n');
  const order = Object.keys(prediction.models).sort((a, b) => (a === 'exact') - (b === 'exact'));
  const header = ['step', ...order.flatMap((m) => [`${m} x (m)`, `${m} y (m)`])].join(',');
  assert(csv.name === 'error-sd.csv', `file name ${csv.name}`);
  assert(lines[0] === header, `CSV header ${lines[0]}, expected ${header}`);
  assert(lines.length === prediction.step.length + 1, `CSV has ${lines.length - 1} rows`);
  const last = lines.at(-1).split(',').map(Number);
  const li = prediction.step.length - 1;
  assert(last[0] === prediction.step[li] && last[header.split(',').indexOf('exact x (m)')] === Math.sqrt(prediction.models.exact.var_x[li]), `last row ${lines.at(-1)}`);
  const png = await save('#chart-sd .downloads button:has-text("download PNG")');
  assert(png.name === 'error-sd.png' && png.bytes.subarray(0, 8).equals(Buffer.from([0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a])), `PNG ${png.name}`);
  assert(png.bytes.length > 5000, `PNG of ${png.bytes.length} bytes`);
  // The trajectory plot: path, reference by kind, ellipses at true size.
  const traj = await save('.panel-trajectory .downloads button:has-text("download CSV")');
  const tHeader = traj.bytes.toString('utf8').split('\n')[0];
  assert(tHeader === 'step,nominal_x (m),nominal_y (m),GPS_x (m),GPS_y (m),exact_mean_x (m),exact_mean_y (m),exact_ellipse95_semi_major (m),exact_ellipse95_semi_minor (m),exact_ellipse95_orientation (rad)', `trajectory CSV header ${tHeader}`);
  const tPng = await save('.panel-trajectory .downloads button:has-text("download PNG")');
  assert(tPng.bytes.subarray(1, 4).toString() === 'PNG' && tPng.bytes.length > 5000, 'trajectory PNG');
  // Every plot on the page has both buttons.
  const bars = await page.$$eval('.chart, .panel-trajectory', (els) => els.filter((e) => e._uplot || e.classList.contains('panel-trajectory'))
    .map((e) => [e.id || 'trajectory', e.querySelectorAll('.downloads button').length]));
  assert(bars.length >= 4 && bars.every(([, n]) => n === 2), `download buttons: ${JSON.stringify(bars)}`);
});

await check('the TUM sample\'s reference is labelled ground truth', async () => {
  const before = await page.evaluate(() => window.driftcast.predictions);
  await page.selectOption('#source', 'sample-tum');
  await page.click('#predict');
  await page.waitForFunction((b) => window.driftcast.predictions > b, before);
  const p = await page.evaluate(() => window.driftcast.lastPrediction);
  assert(p.settings.source.format === 'tum' && p.reference, `TUM read as ${p.settings.source.format}`);
  const legend = await page.textContent('#trajectory-legend');
  assert(legend.includes('reference track (ground truth), dashed') && !legend.includes('GPS'), `legend: ${legend}`);
  const tum = await api('/v1/predictions', { trajectory: { format: 'tum', data: readFileSync(join(repo, 'static/samples/tum-freiburg1_xyz-groundtruth-head.txt'), 'utf8') } });
  assert(p.settings.initial_heading === tum.body.settings.initial_heading,
    `TUM sample predicted from heading ${p.settings.initial_heading}, its own is ${tum.body.settings.initial_heading}`);
  // Ground truth judged against itself, at 100 Hz with the paper's 10 Hz per-step noise: the
  // server's warnings are shown in the honesty panel (issue 27, finding 6).
  await page.waitForFunction(() => window.driftcast.lastEvaluation?.request.trajectories[0].format === 'tum', null, { timeout: 60000 });
  const { report } = await page.evaluate(() => window.driftcast.lastEvaluation);
  assert(report.warnings?.length === 2, `TUM warnings: ${JSON.stringify(report.warnings)}`);
  const shown = await page.$$eval('#honesty-warnings li', (lis) => lis.filter((li) => li.offsetParent).map((li) => li.textContent));
  assert(shown.length === 2 && /own increments/.test(shown[0]) && /sigma_v is 0.01 m per step/.test(shown[1]), `shown: ${shown}`);
  await page.selectOption('#source', 'upload');
  const again = await page.evaluate(() => window.driftcast.predictions);
  await page.click('#predict');
  await page.waitForFunction((b) => window.driftcast.predictions > b, again);
  assert((await page.textContent('#trajectory-legend')).includes('(GPS)'), 'back to the KITTI upload');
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

await check('every moments chart is on a log scale by default, and the toggle makes them linear', async () => {
  const distrs = () => page.evaluate(() => Object.fromEntries(Object.entries(window.driftcast.charts).filter(([, u]) => u).map(([k, u]) => [k, u.scales.y.distr])));
  const log = await distrs();
  // sd: log (distr 3); mean and covariance: symmetric log (asinh, distr 4) for their signs.
  assert(log.sd === 3 && log.mean === 4 && log.cov === 4, `default scales ${JSON.stringify(log)}`);
  await page.uncheck('#log-scale');
  const linear = await distrs();
  assert(Object.values(linear).every((d) => d === 1), `unchecked scales ${JSON.stringify(linear)}`);
  await page.check('#log-scale');
  assert((await distrs()).sd === 3, 'log again');
});

await check('an API error is shown next to the offending field', async () => {
  expectedHttpErrors.add('/v1/predictions');
  const before = await page.evaluate(() => window.driftcast.predictions);
  await page.fill('#sigma_v', '-1');
  await page.click('#predict');
  await page.waitForSelector('#sigma_v-error:not([hidden])');
  const text = await page.textContent('#sigma_v-error');
  assert(/negative/.test(text), `message: ${text}`);
  assert((await page.getAttribute('#sigma_v', 'aria-invalid')) === 'true', 'sigma_v not marked invalid');
  assert((await page.evaluate(() => document.activeElement.id)) === 'sigma_v', 'focus not moved to the field');
  assert((await page.evaluate(() => window.driftcast.predictions)) === before, 'a failed request replaced the prediction');
  await page.selectOption('#preset', 'paper');
  await page.click('#predict');
  await page.waitForFunction((b) => window.driftcast.predictions > b, before);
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

await check('a 20,000-run job on a 4,543-step drive shows a live band while it runs', async () => {
  // The README's goal is a band within 1 s; the time is printed, not asserted (a timed test
  // fails on a busy machine and proves nothing on an idle one: the figure goes in the notes). 4,543 steps like KITTI 2011_10_03_drive_0027; the time is from the
  // click on "Launch" to the live chart holding a band (two checkpoints, each with its partial
  // moments), measured in the page; the job must still be running then.
  const n = 4543;
  const v = new Array(n).fill(1.0);
  const theta = Array.from({ length: n }, (_, i) => 0.004 * Math.sin(i / 300));
  await page.setInputFiles('#file', { name: 'drive-4543.json', mimeType: 'application/json', buffer: Buffer.from(JSON.stringify({ v, theta, rate_hz: 10 })) });
  await page.waitForFunction(() => /detected json/.test(document.getElementById('file-name').textContent));
  const before = await page.evaluate(() => window.driftcast.predictions);
  await page.click('#predict');
  await page.waitForFunction((b) => window.driftcast.predictions > b, before, { timeout: 60000 });
  await page.fill('#runs', '20000');
  await page.fill('#seed', '11');
  const timing = await page.evaluate(() => new Promise((resolve) => {
    const el = document.getElementById('chart-mc-live');
    const t0 = performance.now();
    const previous = window.driftcast.lastJob?.id;
    let first = null;
    const poll = () => {
      // The new job's chart only: launching clears the chart before lastJob changes.
      const u = window.driftcast.lastJob?.id !== previous ? el._uplot : null;
      if (u && first == null && u.data[0].length >= 1) first = performance.now() - t0;
      if (u && u.data[0].length >= 2) {
        resolve({ ms: performance.now() - t0, first, runs: u.data[0].at(-1), text: document.getElementById('mc-progress-text').textContent });
      } else if (performance.now() - t0 > 30000) resolve({ ms: null });
      else requestAnimationFrame(poll);
    };
    document.getElementById('launch').click();
    poll();
  }));
  assert(timing.ms != null, 'no live band within 30 s');
  console.log(`     (first live point ${Math.round(timing.first)} ms, live band ${Math.round(timing.ms)} ms after the click, at ${timing.runs} runs; ${timing.text})`);
  assert(!/^Done/.test(timing.text), `the band came only with the end: ${timing.text}`);
  await page.waitForFunction(() => /^Done/.test(document.getElementById('mc-progress-text').textContent), null, { timeout: 120000 });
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
  const previous = await page.evaluate(() => window.driftcast.lastJob?.id);
  const t0 = Date.now();
  await page.click('#launch');
  // The new job's chart only, read in the same poll that sees it (the previous job's chart
  // may still hold points until the launch clears it).
  const handle = await page.waitForFunction((prev) => {
    const u = document.getElementById('chart-mc-live')._uplot;
    if (window.driftcast.lastJob?.id === prev || !u || u.data[0].length < 3) return null;
    return { labels: u.series.map((s) => s.label), data: u.data, distr: u.scales.y.distr, text: document.getElementById('mc-progress-text').textContent };
  }, previous, { timeout: 120000 });
  const firstMs = Date.now() - t0;
  const live = await handle.jsonValue();
  assert(!/^Done/.test(live.text), `the job ended before the check: ${live.text}`);
  const jobId = await page.evaluate(() => window.driftcast.lastJob.id);
  const status = (await api(`/v1/jobs/${jobId}`)).body.status;
  assert(status === 'running', `job status ${status} while the live curve is drawn`);
  const [runs, sd, hi, lo] = live.data;
  assert(runs.every((r, i) => i === 0 || r > runs[i - 1]), `runs not increasing: ${runs}`);
  assert(sd.every((v, i) => v > 0 && lo[i] < v && v < hi[i]), 'band does not enclose the MC sd');
  const exact = live.labels.indexOf('exact (prediction)');
  assert(exact > 0, `no prediction line: ${live.labels}`);
  assert(live.distr === 3, 'live chart not on a log scale by default');
  console.log(`     (three live points ${firstMs} ms after launch; ${runs.at(-1)} runs drawn)`);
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

/**
 * Overlaps between the tick labels of every chart's x axis (uPlot's computed ticks: positions
 * from valToPos, widths measured in the axis font, labels centred on their tick) and between
 * the trajectory canvas's grid labels (the boxes it drew). Returns [] when none overlap.
 */
async function tickOverlaps() {
  return page.evaluate(() => {
    const ctx = document.createElement('canvas').getContext('2d');
    const overlaps = [];
    let charts = 0;
    for (const el of document.querySelectorAll('.chart')) {
      const u = el._uplot;
      if (!u) continue;
      charts++;
      const axis = u.axes[0];
      ctx.font = axis.font[0];
      const boxes = axis._splits.map((v, i) => [v, axis._values[i]]).filter(([, t]) => t != null && t !== '')
        .map(([v, t]) => { const x = u.valToPos(v, 'x'); const w = ctx.measureText(t).width; return { t, x0: x - w / 2, x1: x + w / 2 }; })
        .sort((a, b) => a.x0 - b.x0);
      if (boxes.length < 2) overlaps.push(`${el.id}: only ${boxes.length} x tick label(s)`);
      for (let i = 1; i < boxes.length; i++) if (boxes[i].x0 < boxes[i - 1].x1) overlaps.push(`${el.id}: "${boxes[i - 1].t}" and "${boxes[i].t}"`);
      // y labels: one line of the axis font's size, centred on their tick.
      const yAxis = u.axes[1];
      const h = yAxis.font[1];
      const ys = yAxis._splits.map((v, i) => [v, yAxis._values[i]]).filter(([, t]) => t != null && t !== '')
        .map(([v, t]) => ({ t, y: u.valToPos(v, 'y') })).sort((a, b) => a.y - b.y);
      for (let i = 1; i < ys.length; i++) if (ys[i].y - ys[i - 1].y < h) overlaps.push(`${el.id} y: "${ys[i - 1].t}" and "${ys[i].t}"`);
    }
    const grid = window.driftcast.plot.tickBoxes;
    for (let i = 0; i < grid.length; i++) for (let j = i + 1; j < grid.length; j++) {
      const [a, b] = [grid[i], grid[j]];
      if (a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h) overlaps.push(`trajectory: "${a.text}" and "${b.text}"`);
    }
    if (grid.length < 4) overlaps.push(`trajectory: ${grid.length} grid labels`);
    return { overlaps, charts };
  });
}

await check('phone width (390×844): one column, no horizontal scroll, no overlapping ticks, tables fit', async () => {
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
  // Back to the KITTI drive, so the honesty chart is drawn too (all seven charts).
  await page.setInputFiles('#file', oxtsPath);
  await page.setInputFiles('#timestamps', timestampsPath);
  await page.waitForFunction(() => /detected kitti_oxts/.test(document.getElementById('file-name').textContent));
  const evaluations = await page.evaluate(() => window.driftcast.evaluations);
  await page.click('#predict');
  await page.waitForFunction((b) => window.driftcast.evaluations > b, evaluations, { timeout: 60000 });
  await page.waitForTimeout(300);
  const ticks = await tickOverlaps();
  assert(ticks.charts === 7, `${ticks.charts} charts drawn, not 7`);
  assert(!ticks.overlaps.length, `overlapping tick labels at 390 px: ${ticks.overlaps.join('; ')}`);
  // The tables fit their panels: nothing cut off at the right, no sideways scrolling.
  const tables = await page.$$eval('table', (ts) => ts.map((t) => {
    const box = t.parentElement;
    return { id: t.id, table: Math.ceil(t.getBoundingClientRect().right), box: Math.floor(box.getBoundingClientRect().right) + 1, scroll: box.scrollWidth, client: box.clientWidth };
  }));
  for (const t of tables) assert(t.table <= t.box && t.scroll <= t.client, `table ${t.id} is cut off: ${JSON.stringify(t)}`);
  await page.locator('.panel-honesty').screenshot({ path: join(shots, 'phone-honesty.png') });
  await page.locator('.panel-mc').screenshot({ path: join(shots, 'phone-monte-carlo.png') });
  await page.locator('.panel-moments').screenshot({ path: join(shots, 'phone-moments.png') });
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
