// driftcast page: wires the form, the API and the four panels together.
//
// Plain ES modules, no build step. State that tests (and curious users) may read is exposed
// on `window.driftcast`: the last request and prediction, the last job, and counters.

import { postJson } from './js/api.js';
import { clearErrors, showProblem } from './js/errors.js';
import {
  PRESETS, PRESET_NOTES, SAMPLES, applyRequestToForm, forgetRequestHeading, jsonTrajectorySteps, loadSample,
  offerAvailableSamples, optionsFromForm, suggestEvery, trajectoryFromFiles,
} from './js/request.js';
import { HonestyPanel } from './js/honesty.js';
import { TrajectoryPlot } from './js/trajectory.js';
import { drawMoments } from './js/moments.js';
import { MonteCarloPanel } from './js/montecarlo.js';
import { FleetPanel } from './js/fleet.js';

const $ = (id) => document.getElementById(id);

const driftcast = (window.driftcast = {
  lastRequest: null,
  lastPrediction: null,
  lastJob: null,
  lastEvaluation: null,
  predictions: 0,
  evaluations: 0,
  charts: {},
});

/** Files picked or dropped; kept here because a drop cannot always be written back to an input. */
const files = { data: null, timestamps: null };

// ───────────── form behaviour ─────────────

function applyPreset() {
  const key = $('preset').value;
  if (PRESETS[key]) for (const [k, v] of Object.entries(PRESETS[key])) $(k).value = v;
  $('preset-hint').textContent = PRESET_NOTES[key];
}

function syncPresetFromSigmas() {
  const match = Object.entries(PRESETS).find(([, p]) => Object.entries(p).every(([k, v]) => Number($(k).value) === v));
  $('preset').value = match ? match[0] : 'custom';
  $('preset-hint').textContent = PRESET_NOTES[$('preset').value];
}

function syncSourceFields() {
  const upload = $('source').value === 'upload';
  $('upload-fields').hidden = !upload;
  const fmt = $('format').value;
  $('timestamps-field').hidden = !(fmt === 'kitti_oxts' || fmt === 'auto');
}

async function onSourceChange() {
  syncSourceFields();
  // A new source brings its own heading: the previous sample's must not rotate it.
  forgetRequestHeading($);
  const key = $('source').value;
  if (!SAMPLES[key]) {
    if (files.data) await onFilesChanged();
    return;
  }
  const { request, trajectory } = await loadSample(key);
  if (request) applyRequestToForm(request, $);
  else $('every').value = suggestEvery(jsonTrajectorySteps(trajectory));
}

async function onFilesChanged() {
  const names = [files.data?.name, files.timestamps?.name].filter(Boolean);
  $('file-name').textContent = names.length ? `Selected: ${names.join(' + ')}` : '';
  if (!files.data) return;
  forgetRequestHeading($);
  // Suggest `every` from the size so a 10⁶-step file gives a few thousand plotted points.
  try {
    const t = await trajectoryFromFiles(files.data, null, $('format').value);
    if (t.request) applyRequestToForm(t.request, $);
    const steps = t.lines ?? jsonTrajectorySteps(t.trajectory);
    if (!t.request?.every) $('every').value = suggestEvery(steps);
    if (t.format && $('format').value === 'auto') $('file-name').textContent += ` — detected ${t.format}, ~${steps} steps`;
  } catch {
    // Reported properly on submit, next to the field.
  }
}

function setupDropzone() {
  const zone = $('dropzone');
  const stop = (e) => { e.preventDefault(); e.stopPropagation(); };
  for (const t of ['dragenter', 'dragover']) zone.addEventListener(t, (e) => { stop(e); zone.classList.add('dragging'); });
  for (const t of ['dragleave', 'drop']) zone.addEventListener(t, (e) => { stop(e); zone.classList.remove('dragging'); });
  zone.addEventListener('drop', (e) => {
    // Two files dropped together: the one named "timestamps" is the KITTI timestamps file.
    for (const f of e.dataTransfer.files) {
      if (/timestamps/i.test(f.name)) files.timestamps = f;
      else files.data = f;
    }
    onFilesChanged();
  });
}

// ───────────── requests ─────────────

async function currentTrajectory() {
  const key = $('source').value;
  if (SAMPLES[key]) return (await loadSample(key)).trajectory;
  return (await trajectoryFromFiles(files.data, files.timestamps, $('format').value)).trajectory;
}

const trajectoryControl = () => (SAMPLES[$('source').value] ? 'source' : 'file');

// ───────────── panels ─────────────

const plot = new TrajectoryPlot($('trajectory-canvas'), $('trajectory-legend'));
driftcast.plot = plot;
const chartEls = { mean: $('chart-mean'), sd: $('chart-sd'), cov: $('chart-cov') };

function renderPrediction() {
  const p = driftcast.lastPrediction;
  if (!p) return;
  const sel = $('ellipse-model');
  const names = Object.keys(p.models);
  const keep = names.includes(sel.value) ? sel.value : names.includes('exact') ? 'exact' : names[0];
  sel.replaceChildren(...names.map((n) => new Option(n, n, false, n === keep)));
  plot.set(p, { model: keep, magnify: $('ellipse-scale').value });
  driftcast.charts = drawMoments(p, { log: $('log-scale').checked, els: chartEls });
}

async function predict(event) {
  event?.preventDefault();
  const form = $('predict-form');
  clearErrors(form);
  const status = $('predict-status');
  const button = $('predict');
  button.disabled = true;
  status.textContent = 'Computing…';
  const t0 = performance.now();
  try {
    const body = { trajectory: await currentTrajectory(), ...optionsFromForm($) };
    const { body: prediction } = await postJson('v1/predictions', body);
    driftcast.lastRequest = body;
    driftcast.lastPrediction = prediction;
    driftcast.predictions += 1;
    renderPrediction();
    status.textContent = `${prediction.steps} steps, ${prediction.step.length} reported, in ${Math.round(performance.now() - t0)} ms.`;
    evaluate().catch(() => {}); // reported in its own panel
  } catch (err) {
    status.textContent = 'Failed; see the messages.';
    showProblem(err, $('form-error'), { trajectoryControl: trajectoryControl() });
  } finally {
    button.disabled = false;
  }
}

// ───────────── honesty report ─────────────

const honesty = new HonestyPanel($);

/** The honesty report of the last prediction's trajectory, noise and models (needs a reference). */
async function evaluate(event) {
  event?.preventDefault();
  const request = driftcast.lastRequest;
  const prediction = driftcast.lastPrediction;
  if (!request || !prediction) return;
  clearErrors($('honesty-form'));
  if (!prediction.reference) {
    honesty.unavailable('This trajectory has no reference track (GPS or ground truth): nothing to check the models against.');
    return;
  }
  try {
    const report = await honesty.evaluate({ trajectory: request.trajectory, noise: request.noise, models: request.models });
    if (report) {
      driftcast.lastEvaluation = { request: honesty.body, report };
      driftcast.evaluations += 1;
    }
  } catch (err) {
    $('honesty-status').textContent = 'Failed; see the message.';
    // The report's own fields are the panel's; the rest of the body is the form's above.
    const fields = err.problem?.errors ?? [];
    for (const f of fields) if (f.pointer?.startsWith('/window_lengths_s')) f.pointer = '/honesty_lengths';
    showProblem(err, $('honesty-error'), { trajectoryControl: trajectoryControl() });
    throw err;
  }
}

const mc = new MonteCarloPanel($, ({ job }) => { driftcast.lastJob = job; }, () => driftcast.lastPrediction);

async function launchJob(event) {
  event.preventDefault();
  clearErrors($('mc-form'));
  clearErrors($('predict-form'));
  $('mc-error').hidden = true;
  const button = $('launch');
  button.disabled = true;
  try {
    const runsText = $('runs').value.trim();
    const body = { trajectory: await currentTrajectory(), ...optionsFromForm($, { forJob: true }) };
    body.runs = runsText === '' ? undefined : Number.isFinite(Number(runsText)) ? Number(runsText) : runsText;
    const seed = $('seed').value.trim();
    let text = JSON.stringify({ ...body, seed: seed === '' ? undefined : '__SEED__' });
    // Seeds are u64: splice the digits in verbatim, since a JS number would round past 2⁵³.
    if (seed !== '') text = text.replace('"__SEED__"', /^\d{1,20}$/.test(seed) ? seed : JSON.stringify(seed));
    await mc.launch(text);
  } catch (err) {
    showProblem(err, $('mc-error'), { trajectoryControl: trajectoryControl() });
  } finally {
    button.disabled = false;
  }
}

// ───────────── start ─────────────

$('preset').addEventListener('change', applyPreset);
// A heading typed by the user is theirs, not the loaded request's (`forgetRequestHeading`).
$('initial_heading').addEventListener('input', () => { delete $('initial_heading').dataset.fromRequest; });
for (const k of ['sigma_v', 'sigma_theta', 'sigma_beta']) $(k).addEventListener('input', syncPresetFromSigmas);
$('source').addEventListener('change', () => onSourceChange().catch((e) => showProblem(e, $('form-error'))));
$('format').addEventListener('change', () => { syncSourceFields(); onFilesChanged(); });
$('file').addEventListener('change', () => { files.data = $('file').files[0] || null; onFilesChanged(); });
$('timestamps').addEventListener('change', () => { files.timestamps = $('timestamps').files[0] || null; onFilesChanged(); });
$('predict-form').addEventListener('submit', predict);
$('mc-form').addEventListener('submit', launchJob);
$('honesty-form').addEventListener('submit', (e) => evaluate(e).catch(() => {}));
$('log-scale').addEventListener('change', renderPrediction);
$('ellipse-model').addEventListener('change', renderPrediction);
$('ellipse-scale').addEventListener('change', renderPrediction);
setupDropzone();
applyPreset();

new FleetPanel($).start();

// Show something on first load: the first bundled sample this server has, predicted once.
driftcast.ready = offerAvailableSamples($('source'))
  .then(() => onSourceChange())
  .then(() => predict())
  .catch((e) => showProblem(e, $('form-error')));
