// Thin helpers over uPlot (a global from the vendored IIFE build) for the step-axis charts.

const HEIGHT = 220;

/**
 * (Re)build a uPlot chart in `el`. `series`: [{label, data, color, dash, width, fill}];
 * `bands`: [[hiIndex, loIndex, fill]] into `series` (0-based). `scale`: 'linear' | 'log' | 'symlog'.
 */
export function lineChart(el, { title, x, series, bands = [], scale = 'linear', yLabel, xLabel = 'step' }) {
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
    scales: { x: { time: false }, y },
    axes: [{ label: xLabel }, { label: yLabel, size: 72, values: (u, splits) => splits.map(fmtTick) }],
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
        points: { show: false },
        value: (u, v) => (v == null ? '—' : Number(v).toPrecision(4)),
      })),
    ],
    bands: bands.map(([hi, lo, fill]) => ({ series: [hi + 1, lo + 1], fill })),
  };
  const u = new uPlot(opts, [x, ...series.map((s) => prep(s.data))], el);
  el._uplot = u;
  // Follow the panel's width (grid reflow, phone rotation).
  el._resize = new ResizeObserver(() => {
    const w = Math.max(200, el.clientWidth);
    if (Math.abs(w - u.width) > 2) u.setSize({ width: w, height: HEIGHT });
  });
  el._resize.observe(el);
  return u;
}

/** Tick labels with enough digits for small errors (uPlot's default rounds 0.0015 to 0.002). */
function fmtTick(v) {
  if (v == null) return '';
  if (v === 0) return '0';
  const a = Math.abs(v);
  return a >= 1e-3 && a < 1e5 ? String(+v.toPrecision(3)) : v.toExponential(1);
}

export function clearChart(el) {
  el._uplot?.destroy();
  el._resize?.disconnect();
  el._uplot = null;
  el.replaceChildren();
}

export const sqrtAll = (a) => a.map((v) => (v >= 0 ? Math.sqrt(v) : null));
