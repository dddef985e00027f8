// The request body from the form: trajectory source, noise, models and options.
//
// One builder serves both POST /v1/predictions and POST /v1/jobs, so a Monte Carlo job always
// checks exactly the trajectory and noise that the plots above show.

import { apiUrl } from './api.js';

/** Noise presets. The assumptions are shown in the UI (see `PRESET_NOTES`). */
export const PRESETS = {
  paper: { sigma_v: 0.01, sigma_theta: 0.0005, sigma_beta: 0.005 },
  mems: { sigma_v: 0.02, sigma_theta: 0.005, sigma_beta: 0.01 },
};
export const PRESET_NOTES = {
  paper: 'Zhang et al. 2022, Table 2: σv 0.01 m, σθ 0.0005 rad, σβ 0.005 rad per step (wheel odometry + good gyro).',
  mems: 'Assumed, not from a datasheet: a consumer MEMS gyro integrated over one step (~0.1 s at 10 Hz) gives ' +
    'σθ ≈ 0.005 rad/step; wheel/speed noise σv 0.02 m and slip σβ 0.01 rad per step.',
  custom: 'Your own sds per step.',
};

/**
 * The bundled samples, by the source menu's value. The server says which it has
 * (`samples/index.json`): the KITTI drive is non-commercial and only in a `kitti-sample` build.
 */
export const SAMPLES = {
  'sample-synthetic': { url: 'samples/synthetic-route.json', kind: 'request', label: 'Synthetic route' },
  'sample-kitti': { url: 'samples/kitti-2011_09_26_drive_0001.json', kind: 'request', label: 'KITTI 2011_09_26 drive 0001' },
  'sample-tum': { url: 'samples/tum-freiburg1_xyz-groundtruth-head.txt', kind: 'tum', label: 'TUM freiburg1_xyz (head)' },
};

/** Aim for at most this many reported steps: the charts and the response stay small. */
const TARGET_POINTS = 5000;

/** Guess a trajectory file's format from its name and first data line. */
export function detectFormat(name, text) {
  const lower = (name || '').toLowerCase();
  if (lower.endsWith('.json')) return 'json';
  const head = text.slice(0, 4096);
  if (/^\s*[{[]/.test(head)) return 'json';
  if (lower.includes('oxts')) return 'kitti_oxts';
  if (/^#\s*timestamp\b.*p_RS_R_x/im.test(head) || lower.endsWith('.csv')) return 'euroc';
  const line = head.split(/\r?\n/).find((l) => l.trim() && !l.trim().startsWith('#'));
  if (!line) return null;
  const n = line.trim().split(/[\s,]+/).length;
  if (n === 8) return 'tum';
  if (n === 12) return 'kitti_poses';
  if (n >= 30) return 'kitti_oxts';
  return null;
}

/** Count data lines cheaply, for the `every` suggestion. */
export function countDataLines(text) {
  let n = 0;
  let start = 0;
  while (start < text.length) {
    let end = text.indexOf('\n', start);
    if (end < 0) end = text.length;
    const c = text.charCodeAt(start);
    if (end > start + 1 && c !== 35 /* # */) n++;
    start = end + 1;
  }
  return n;
}

export function suggestEvery(steps) {
  return Math.max(1, Math.ceil(steps / TARGET_POINTS));
}

/** Steps in a JSON trajectory object, for the `every` suggestion. */
export function jsonTrajectorySteps(t) {
  if (Array.isArray(t?.v)) return t.v.length;
  if (Array.isArray(t?.steps)) return t.steps.length;
  if (typeof t?.data === 'string') return countDataLines(t.data);
  return 0;
}

/** Keep only the source menu's samples that this server has; the first left is selected. */
export async function offerAvailableSamples(select) {
  const res = await fetch(apiUrl('samples/index.json'), { headers: { accept: 'application/json' } });
  const have = new Set(res.ok ? (await res.json()).samples : []);
  for (const [key, sample] of Object.entries(SAMPLES)) {
    if (!have.has(sample.url)) select.querySelector(`option[value="${key}"]`)?.remove();
  }
  select.selectedIndex = 0;
}

/**
 * What the reference track is, from the format the server read (`settings.source.format`):
 * the KITTI raw OXTS track is the GPS position; the pose formats' poses are ground truth.
 */
export function referenceKind(prediction) {
  const format = prediction?.settings?.source?.format;
  if (format === 'kitti_oxts') return 'GPS';
  if (['tum', 'euroc', 'kitti_poses'].includes(format)) return 'ground truth';
  return 'reference';
}

const sampleCache = new Map();

/** The trajectory of a bundled sample; for a request sample, the whole request too. */
export async function loadSample(key) {
  const sample = SAMPLES[key];
  if (!sampleCache.has(key)) {
    const res = await fetch(apiUrl(sample.url));
    if (!res.ok) throw new Error(`sample ${sample.url}: HTTP ${res.status}`);
    sampleCache.set(key, sample.kind === 'request' ? await res.json() : await res.text());
  }
  const body = sampleCache.get(key);
  if (sample.kind === 'request') return { trajectory: body.trajectory, request: body };
  return { trajectory: { format: sample.kind, data: body }, request: null };
}

/** The trajectory from uploaded files. `format` is the select's value (may be "auto"). */
export async function trajectoryFromFiles(file, timestampsFile, format) {
  if (!file) {
    const err = new Error('choose a trajectory file (or a bundled sample)');
    err.problem = { title: 'No file', errors: [{ pointer: '/trajectory', detail: 'choose a trajectory file, or drop one here' }] };
    throw err;
  }
  const text = await file.text();
  const fmt = format === 'auto' ? detectFormat(file.name, text) : format;
  if (!fmt) {
    const err = new Error('unknown format');
    err.problem = { title: 'Unknown format', errors: [{ pointer: '/trajectory/format', detail: `cannot tell the format of ${file.name}; pick it in the list` }] };
    throw err;
  }
  if (fmt === 'json') {
    let parsed;
    try {
      parsed = JSON.parse(text);
    } catch (e) {
      const err = new Error('bad JSON');
      err.problem = { title: 'Malformed JSON', errors: [{ pointer: '/trajectory', detail: `${file.name}: ${e.message}` }] };
      throw err;
    }
    // A whole request (like the bundled sample) or just its trajectory.
    if (parsed && typeof parsed === 'object' && 'trajectory' in parsed) return { trajectory: parsed.trajectory, request: parsed, format: fmt };
    return { trajectory: parsed, request: null, format: fmt };
  }
  const trajectory = { format: fmt, data: text };
  if (fmt === 'kitti_oxts' && timestampsFile) trajectory.timestamps = await timestampsFile.text();
  return { trajectory, request: null, format: fmt, lines: countDataLines(text) };
}

function numberOrUndefined(el) {
  const s = el.value.trim();
  return s === '' ? undefined : Number(s);
}

/** Write a request's options into the form (used when a sample or JSON request is loaded). */
export function applyRequestToForm(req, $) {
  if (req.noise) {
    for (const k of ['sigma_v', 'sigma_theta', 'sigma_beta']) if (req.noise[k] !== undefined) $(k).value = req.noise[k];
    if (req.noise.distribution) $('distribution').value = req.noise.distribution;
    const preset = Object.entries(PRESETS).find(([, p]) => ['sigma_v', 'sigma_theta', 'sigma_beta'].every((k) => Number($(k).value) === p[k]));
    $('preset').value = preset ? preset[0] : 'custom';
    $('preset').dispatchEvent(new Event('change'));
  }
  if (Array.isArray(req.models)) {
    for (const box of document.querySelectorAll('input[name="models"]')) box.checked = req.models.includes(box.value);
  }
  if (req.every) $('every').value = req.every;
  if (req.input) $('input').value = req.input;
  if (req.confidence) $('confidence').value = req.confidence;
  if (req.initial_heading !== undefined) {
    $('initial_heading').value = req.initial_heading ?? '';
    // The heading belongs to this request's trajectory: `forgetRequestHeading` clears it when
    // another source is chosen (a user's own value stays).
    $('initial_heading').dataset.fromRequest = 'true';
  }
  if (req.initial_heading_sd !== undefined) $('initial_heading_sd').value = req.initial_heading_sd;
}

/**
 * Clear the initial heading a loaded request (such as a bundled sample) wrote into the form, so
 * that the next file is predicted from its own heading, as the CLI and the API do. A heading the
 * user typed is theirs and stays.
 */
export function forgetRequestHeading($) {
  const field = $('initial_heading');
  if (field.dataset.fromRequest !== 'true') return;
  field.value = '';
  delete field.dataset.fromRequest;
}

/**
 * The shared option fields from the form. Values are sent as typed (a non-number becomes null)
 * so the server, not the page, judges them and points at the field.
 */
export function optionsFromForm($, { forJob = false } = {}) {
  const num = (id) => {
    const v = numberOrUndefined($(id));
    return v === undefined ? undefined : Number.isFinite(v) ? v : $(id).value;
  };
  const body = {
    noise: {
      sigma_v: num('sigma_v'),
      sigma_theta: num('sigma_theta'),
      sigma_beta: num('sigma_beta'),
      distribution: $('distribution').value,
    },
    models: [...document.querySelectorAll('input[name="models"]:checked')].map((b) => b.value),
    every: num('every'),
    confidence: num('confidence'),
    initial_heading: num('initial_heading'),
    initial_heading_sd: num('initial_heading_sd'),
  };
  // Jobs simulate from the true path: they take no `input` field.
  if (!forJob) body.input = $('input').value;
  for (const k of Object.keys(body)) if (body[k] === undefined) delete body[k];
  for (const k of Object.keys(body.noise)) if (body.noise[k] === undefined) delete body.noise[k];
  return body;
}
