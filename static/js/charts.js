// Thin helpers over uPlot (a global from the vendored IIFE build) for the step-axis charts.

import { downloadBar } from './download.js';

const HEIGHT = 220;
/** Free pixels between two x tick labels. */
const TICK_GAP_PX = 16;

let measureCtx = null;
function textWidth(text, font) {
  measureCtx ??= document.createElement('canvas').getContext('2d');
  measureCtx.font = font;
  return measureCtx.measureText(text).width;
}

/**
 * The x axis's minimum distance between ticks: the widest label it can show plus a gap, so the
 * labels never touch, however narrow the chart (a phone) and however long the numbers.
 */
function xTickSpace(u, axisIdx, min, max) {
  const font = u.axes[axisIdx].font?.[0] ?? '12px sans-serif';
  const span = Math.abs(max - min);
  const probes = [min, max, (min + max) / 2, min + span / 3].map(fmtTick);
  return Math.max(50, ...probes.map((t) => textWidth(t, font) + TICK_GAP_PX));
}

/** Free pixels between two y tick labels (font height included). */
const Y_LABEL_PX = 16;

/**
 * Keep only y ticks at least Y_LABEL_PX apart, zero first: the symmetric-log scale puts its
 * ticks densely around zero (±0.001, ±0.0015 …), where their labels would overlap.
 */
function yTickFilter(u, splits) {
  const kept = [];
  // On the symmetric-log scale the decades far from zero come next (±1 before ±0.001).
  const symlog = u.scales.y.distr === 4;
  const order = splits.map((v, i) => i).sort((a, b) => (splits[a] === 0 ? -1 : splits[b] === 0 ? 1
    : symlog ? Math.abs(splits[b]) - Math.abs(splits[a]) : 0));
  const out = splits.map(() => null);
  for (const i of order) {
    const y = u.valToPos(splits[i], 'y');
    if (kept.every((k) => Math.abs(k - y) >= Y_LABEL_PX)) {
      kept.push(y);
      out[i] = splits[i];
    }
  }
  return out;
}

/**
 * The ticks of a symmetric-log axis: 0 and ±10^k for each decade from the linear threshold
 * (`asinh`) to the range's ends. uPlot's own splits of an asinh axis are irregular (0.02,
 * 0.002, 2.0e-4, 0, −0.001) and on some ranges fail altogether (a RangeError at phone width).
 */
function symlogSplits(u, axisIdx, min, max) {
  const threshold = u.scales.y.asinh;
  const top = Math.max(Math.abs(min), Math.abs(max));
  if (!(threshold > 0 && top > 0 && Number.isFinite(top))) return [0];
  const lo = Math.floor(Math.log10(threshold));
  const hi = Math.ceil(Math.log10(top));
  const decades = [];
  for (let k = Math.max(lo, hi - 30); k <= hi; k++) decades.push(10 ** k);
  const negative = decades.map((d) => -d).filter((v) => v >= min).reverse();
  const positive = decades.filter((v) => v <= max);
  return [...negative, ...(min <= 0 && max >= 0 ? [0] : []), ...positive];
}

/**
 * (Re)build a uPlot chart in `el`. `series`: [{label, data, color, dash, width, fill}];
 * `bands`: [[hiIndex, loIndex, fill]] into `series` (0-based). `scale`: 'linear' | 'log' | 'symlog'.
 * `name` and `units` (for the x and the y values) label the chart's CSV download.
 */
export function lineChart(el, { title, x, series, bands = [], scale = 'linear', yLabel, xLabel = 'step', name, xUnit = '', xScale = 'linear', points = false }) {
  el._uplot?.destroy();
  el._resize?.disconnect();
  // Log scales cannot show values ≤ 0: leave gaps there instead of breaking the axis.
  const prep = (d) => (scale === 'log' ? d.map((v) => (v > 0 ? v : null)) : d);
  let maxAbs = 0;
  for (const s of series) for (const v of s.data) if (v != null && Math.abs(v) > maxAbs) maxAbs = Math.abs(v);
  const y = scale === 'log' ? { distr: 3 } : scale === 'symlog' ? { distr: 4, asinh: Math.max(maxAbs * 1e-3, 1e-12) } : {};
  const opts = {
    title,
    width: Math.max(200, el.clientWidth),
    height: HEIGHT,
    // A log x axis spans exactly the data (not the enclosing decades).
    scales: { x: xScale === 'log' ? { time: false, distr: 3, range: (u, min, max) => [min, max] } : { time: false }, y },
    axes: [
      { label: xLabel, space: xTickSpace, values: (u, splits) => splits.map(fmtTick) },
      {
        label: yLabel, size: 72, filter: yTickFilter, values: (u, splits) => splits.map(fmtTick),
        ...(scale === 'symlog' ? { splits: symlogSplits } : {}),
      },
    ],
    // Legend markers drawn in the series' own line style, so solid (x) and dashed (y) tell apart.
    legend: { live: true, markers: { width: 2, dash: (u, i) => (u.series[i].dash?.length ? 'dashed' : 'solid') } },
    cursor: { drag: { x: true, y: false } },
    series: [
      { label: xLabel },
      ...series.map((s) => ({
        label: s.label,
        stroke: s.color,
        width: s.width ?? 1.5,
        dash: s.dash,
        points: { show: points },
        value: (u, v) => (v == null ? '—' : Number(v).toPrecision(4)),
      })),
    ],
    bands: bands.map(([hi, lo, fill]) => ({ series: [hi + 1, lo + 1], fill })),
  };
  const u = new uPlot(opts, [x, ...series.map((s) => prep(s.data))], el);
  el._uplot = u;
  // The plotted numbers as given (before the log scale's gaps), for the CSV.
  const unit = (s) => (s ? ` (${s})` : '');
  el._table = {
    header: [`${xLabel}${unit(xUnit)}`, ...series.map((s) => `${s.label}${unit(s.unit ?? yLabel)}`)],
    columns: [x, ...series.map((s) => s.data)],
  };
  el._bar ??= downloadBar({
    name: name ?? (el.id || 'chart'),
    label: title,
    csv: () => tableCsv(el._table),
    canvas: () => chartImage(el._uplot),
  });
  el.append(el._bar); // after the chart
  // Follow the panel's width (grid reflow, phone rotation).
  el._resize = new ResizeObserver(() => {
    const w = Math.max(200, el.clientWidth);
    if (Math.abs(w - u.width) > 2) u.setSize({ width: w, height: HEIGHT });
  });
  el._resize.observe(el);
  return u;
}

/** RFC 4180 CSV of equal-length columns under a header; empty cells for gaps. */
export function tableCsv({ header, columns }) {
  const quote = (s) => (/[",\n]/.test(s) ? `"${s.replace(/"/g, '""')}"` : s);
  const n = Math.max(0, ...columns.map((c) => c.length));
  const lines = [header.map(quote).join(',')];
  for (let i = 0; i < n; i++) lines.push(columns.map((c) => (c[i] == null || !Number.isFinite(c[i]) ? '' : String(c[i]))).join(','));
  return lines.join('\n') + '\n';
}

/** The chart's canvas (axes, ticks, lines) on white under its title, as one canvas for a PNG. */
function chartImage(u) {
  const src = u.ctx.canvas;
  const titleH = 28 * (window.devicePixelRatio || 1);
  const out = document.createElement('canvas');
  out.width = src.width;
  out.height = src.height + titleH;
  const ctx = out.getContext('2d');
  ctx.fillStyle = '#fff';
  ctx.fillRect(0, 0, out.width, out.height);
  ctx.fillStyle = '#1c1f24';
  ctx.font = `bold ${Math.round(titleH * 0.5)}px system-ui, sans-serif`;
  ctx.textAlign = 'center';
  ctx.fillText(u.root.querySelector('.u-title')?.textContent ?? '', out.width / 2, titleH * 0.7);
  ctx.drawImage(src, 0, titleH);
  return out;
}

/** Tick labels with enough digits for small errors (uPlot's default rounds 0.0015 to 0.002). */
export function fmtTick(v) {
  if (v == null) return '';
  if (v === 0) return '0';
  const a = Math.abs(v);
  return a >= 1e-3 && a < 1e5 ? String(+v.toPrecision(3)) : v.toExponential(1);
}

export function clearChart(el) {
  el._uplot?.destroy();
  el._resize?.disconnect();
  el._uplot = null;
  el._bar = null;
  el._table = null;
  el.replaceChildren();
}

export const sqrtAll = (a) => a.map((v) => (v >= 0 ? Math.sqrt(v) : null));
