// The trajectory panel: nominal path, reference track and error ellipses on a plain <canvas>.
//
// A plain canvas (not uPlot) because the plot needs equal axis scaling and rotated ellipses.
// Big trajectories: the polyline is thinned to about one vertex per pixel column and the
// ellipses to at most MAX_ELLIPSES, so drawing stays fast at 10⁶ reported steps.

import { modelColor, NOMINAL_COLOR, REFERENCE_COLOR } from './colors.js';
import { downloadBar } from './download.js';
import { tableCsv } from './charts.js';
import { referenceKind } from './request.js';

const MAX_ELLIPSES = 40;
const MAX_VERTICES = 20000;
const PAD = 36; // px around the data, room for tick labels
const TICK_FONT = '11px system-ui, sans-serif';
const TICK_GAP_PX = 12; // free pixels between two grid labels
const X_LABEL_STRIP_PX = 18; // the bottom strip holds the x labels: no y label there

/** Indices 0..n-1 thinned to at most `max`, always keeping the last. */
export function strideIndices(n, max) {
  const stride = Math.max(1, Math.ceil(n / max));
  const out = [];
  for (let i = stride - 1; i < n; i += stride) out.push(i);
  if (n && out[out.length - 1] !== n - 1) out.push(n - 1);
  return out;
}

/** The largest 1-2-5 number ≤ x (x ≥ 1), for a readable magnification factor. */
function niceFloor(x) {
  const pow = 10 ** Math.floor(Math.log10(x));
  const f = x / pow;
  return (f >= 5 ? 5 : f >= 2 ? 2 : 1) * pow;
}

/** Share of the path's extent that the largest ellipse's semi-major axis gets with 'auto'. */
const AUTO_ELLIPSE_SHARE = 0.04;

/**
 * The magnification for the ellipses: `requested` when it is a number, else ('auto') the 1-2-5
 * factor that makes the largest semi-major axis about AUTO_ELLIPSE_SHARE of the path's extent
 * (never below ×1: ellipses are never shrunk).
 */
export function autoMagnify(requested, pathSpan, largestSemiMajor) {
  if (Number.isFinite(requested) && requested > 0) return requested;
  if (!(largestSemiMajor > 0) || !(pathSpan > 0)) return 1;
  const factor = (AUTO_ELLIPSE_SHARE * pathSpan) / largestSemiMajor;
  return factor <= 1 ? 1 : niceFloor(factor);
}

function niceStep(range, target) {
  const raw = range / Math.max(1, target);
  const pow = 10 ** Math.floor(Math.log10(raw));
  const f = raw / pow;
  return (f < 1.5 ? 1 : f < 3.5 ? 2 : f < 7.5 ? 5 : 10) * pow;
}

/** The 1-2-5 number after `step` (1 → 2 → 5 → 10). */
function nextNice(step) {
  const pow = 10 ** Math.floor(Math.log10(step) + 1e-9);
  const f = Math.round(step / pow);
  return (f < 2 ? 2 : f < 5 ? 5 : 10) * pow;
}

export class TrajectoryPlot {
  constructor(canvas, legend) {
    this.canvas = canvas;
    this.legend = legend;
    /** The grid labels last drawn, as boxes in CSS pixels ({text, x, y, w, h}). */
    this.tickBoxes = [];
    legend.after(downloadBar({ name: 'trajectory', label: 'trajectory and error ellipses', csv: () => this.csv(), canvas: () => canvas }));
    this.prediction = null;
    this.model = null;
    this.scale = 1;
    // Redraw at the new size (and device pixel ratio) when the layout changes.
    new ResizeObserver(() => this.draw()).observe(canvas.parentElement);
  }

  /** `magnify`: a factor, or 'auto' (any non-number) to choose one that makes ellipses visible. */
  set(prediction, { model, magnify }) {
    this.prediction = prediction;
    this.model = model;
    this.requestedMagnify = Number(magnify);
    this.magnify = 1;
    this.draw();
  }

  /** Resolve 'auto' against the path's extent and the largest true-size ellipse. */
  resolveMagnify() {
    const p = this.prediction;
    const e = p?.models?.[this.model]?.ellipse;
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    const grow = (x, y) => {
      if (!Number.isFinite(x) || !Number.isFinite(y)) return;
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    };
    p.nominal.x.forEach((x, i) => grow(x, p.nominal.y[i]));
    p.reference?.x.forEach((x, i) => grow(x, p.reference.y[i]));
    const span = Math.max(x1 - x0, y1 - y0);
    const largest = e ? Math.max(0, ...e.semi_major.filter(Number.isFinite)) : 0;
    this.magnify = autoMagnify(this.requestedMagnify, span, largest);
    this.canvas.dataset.magnify = String(this.magnify);
  }

  /** Ellipses to draw: {cx, cy, a, b, angle} in metres. */
  ellipses() {
    const p = this.prediction;
    const m = p?.models?.[this.model];
    if (!m?.ellipse) return [];
    const e = m.ellipse;
    return strideIndices(p.step.length, MAX_ELLIPSES).map((i) => ({
      cx: p.nominal.x[i] + m.mean_x[i],
      cy: p.nominal.y[i] + m.mean_y[i],
      a: Math.max(0, e.semi_major[i] * this.magnify),
      b: Math.max(0, e.semi_minor[i] * this.magnify),
      angle: e.orientation[i],
    }));
  }

  draw() {
    const { canvas } = this;
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth;
    const h = canvas.clientHeight;
    if (!w || !h) return;
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    const ctx = canvas.getContext('2d');
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = '#fff';
    ctx.fillRect(0, 0, w, h);
    const p = this.prediction;
    if (!p || !p.step.length) return;

    this.resolveMagnify();
    const ells = this.ellipses();
    const ref = p.reference;
    // Bounds over everything drawn, ellipses included.
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    const grow = (x, y) => {
      if (!Number.isFinite(x) || !Number.isFinite(y)) return;
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    };
    p.nominal.x.forEach((x, i) => grow(x, p.nominal.y[i]));
    if (ref) ref.x.forEach((x, i) => grow(x, ref.y[i]));
    for (const e of ells) { grow(e.cx - e.a, e.cy - e.a); grow(e.cx + e.a, e.cy + e.a); }
    if (!Number.isFinite(x0)) return;
    const span = Math.max(x1 - x0, y1 - y0, 1e-6);
    // Equal scaling: one metre is the same number of pixels on both axes.
    const scale = Math.min((w - 2 * PAD) / Math.max(x1 - x0, span * 1e-3), (h - 2 * PAD) / Math.max(y1 - y0, span * 1e-3));
    this.scale = scale;
    const cxm = (x0 + x1) / 2;
    const cym = (y0 + y1) / 2;
    const px = (x) => w / 2 + (x - cxm) * scale;
    const py = (y) => h / 2 - (y - cym) * scale; // y up

    this.drawGrid(ctx, w, h, scale, cxm, cym, px, py);

    // Reference dashed on top of the nominal: with reference input the two nearly coincide.
    this.polyline(ctx, p.nominal.x, p.nominal.y, px, py, NOMINAL_COLOR, [], 2.5);
    if (ref) this.polyline(ctx, ref.x, ref.y, px, py, REFERENCE_COLOR, [6, 6], 1.5);

    const color = modelColor(this.model);
    ctx.strokeStyle = color;
    ctx.fillStyle = color + '22';
    ctx.lineWidth = 1.25;
    ctx.setLineDash([]);
    let largestPx = 0;
    for (const e of ells) {
      largestPx = Math.max(largestPx, e.a * scale);
      ctx.beginPath();
      // Canvas y points down, so the angle from +x turns the other way.
      ctx.ellipse(px(e.cx), py(e.cy), Math.max(e.a * scale, 0.5), Math.max(e.b * scale, 0.5), -e.angle, 0, 2 * Math.PI);
      ctx.fill();
      ctx.stroke();
    }
    // The drawn semi-major axis of the largest ellipse, in CSS pixels (the page test reads it).
    this.canvas.dataset.largestEllipsePx = largestPx.toFixed(1);
    this.updateLegend(ref, ells);
  }

  polyline(ctx, xs, ys, px, py, color, dash, width) {
    const idx = strideIndices(xs.length, MAX_VERTICES);
    ctx.beginPath();
    ctx.strokeStyle = color;
    ctx.setLineDash(dash);
    ctx.lineWidth = width;
    ctx.moveTo(px(xs[0]), py(ys[0]));
    for (const i of idx) ctx.lineTo(px(xs[i]), py(ys[i]));
    ctx.stroke();
    ctx.setLineDash([]);
  }

  drawGrid(ctx, w, h, scale, cxm, cym, px, py) {
    const xmin = cxm - w / 2 / scale;
    const xmax = cxm + w / 2 / scale;
    const ymin = cym - h / 2 / scale;
    const ymax = cym + h / 2 / scale;
    ctx.strokeStyle = '#e6e8ec';
    ctx.fillStyle = '#555d68';
    ctx.lineWidth = 1;
    ctx.font = TICK_FONT;
    let step = niceStep(Math.max(w, h) / scale, 8);
    const label = (v) => (Math.abs(v) < step / 2 ? '0' : +v.toPrecision(6)) + ' m';
    // Widen the grid until the widest x label fits between two lines (phones, long numbers).
    const widest = () => Math.max(...[xmin, xmax, (xmin + xmax) / 2].map((v) => ctx.measureText(label(Math.round(v / step) * step)).width));
    for (let i = 0; i < 10 && step * scale < widest() + TICK_GAP_PX; i++) step = nextNice(step);
    const boxes = [];
    const text = (t, x, y) => {
      ctx.fillText(t, x, y);
      boxes.push({ text: t, x, y: y - 11, w: ctx.measureText(t).width, h: 11 });
    };
    for (let x = Math.ceil(xmin / step) * step; x <= xmax; x += step) {
      ctx.beginPath(); ctx.moveTo(px(x), 0); ctx.lineTo(px(x), h); ctx.stroke();
      text(label(x), px(x) + 2, h - 4);
    }
    for (let y = Math.ceil(ymin / step) * step; y <= ymax; y += step) {
      ctx.beginPath(); ctx.moveTo(0, py(y)); ctx.lineTo(w, py(y)); ctx.stroke();
      if (py(y) - 2 < h - X_LABEL_STRIP_PX) text(label(y), 2, py(y) - 2);
    }
    this.tickBoxes = boxes;
  }

  /** The plotted numbers: the nominal path, the reference and the ellipses at true size. */
  csv() {
    const p = this.prediction;
    if (!p) return tableCsv({ header: ['step'], columns: [[]] });
    const kind = referenceKind(p);
    const m = p.models?.[this.model];
    const e = m?.ellipse;
    const header = ['step', 'nominal_x (m)', 'nominal_y (m)'];
    const columns = [p.step, p.nominal.x, p.nominal.y];
    if (p.reference) {
      header.push(`${kind}_x (m)`, `${kind}_y (m)`);
      columns.push(p.reference.x, p.reference.y);
    }
    if (e) {
      const conf = Math.round(e.confidence * 100);
      header.push(`${this.model}_mean_x (m)`, `${this.model}_mean_y (m)`, `${this.model}_ellipse${conf}_semi_major (m)`,
        `${this.model}_ellipse${conf}_semi_minor (m)`, `${this.model}_ellipse${conf}_orientation (rad)`);
      columns.push(m.mean_x, m.mean_y, e.semi_major, e.semi_minor, e.orientation);
    }
    return tableCsv({ header, columns });
  }

  updateLegend(ref, ells) {
    const items = [[NOMINAL_COLOR, 'nominal dead-reckoned path', false]];
    if (ref) items.push([REFERENCE_COLOR, `reference track (${referenceKind(this.prediction)}), dashed`, true]);
    if (ells.length) {
      const conf = this.prediction.models[this.model].ellipse.confidence;
      const auto = Number.isFinite(this.requestedMagnify) ? '' : ' (auto)';
      const mag = this.magnify === 1 ? `, ×1: true size${auto}` : `, magnified ×${this.magnify}${auto}`;
      items.push([modelColor(this.model), `${Math.round(conf * 100)} % error ellipses, ${this.model} model (${ells.length} shown${mag})`]);
    }
    this.legend.replaceChildren(...items.map(([c, text, dashed]) => {
      const li = document.createElement('li');
      const sw = document.createElement('span');
      // The swatch is a line in the plot's own style: solid, or dashed like the reference.
      sw.className = 'swatch';
      sw.style.borderTop = `3px ${dashed ? 'dashed' : 'solid'} ${c}`;
      li.append(sw, text);
      return li;
    }));
    const last = ells[ells.length - 1];
    const p = this.prediction;
    this.canvas.setAttribute('aria-label', `Trajectory of ${p.steps} steps` +
      (last ? `; final ellipse semi-major ${(last.a / this.magnify).toPrecision(3)} m` : ''));
  }
}
