// The moments panel: mean, sd and covariance of the error against step, one line per model.

import { lineChart } from './charts.js';
import { modelColor } from './colors.js';
import { sqrtAll } from './charts.js';

const X = undefined; // solid
const Y = [6, 4]; // dashed

export function drawMoments(prediction, { log, els }) {
  const x = prediction.step;
  // The exact model last, so it is drawn on top of the others where the curves coincide.
  const models = Object.entries(prediction.models).sort(([a], [b]) => (a === 'exact') - (b === 'exact'));
  const mean = [];
  const sd = [];
  const cov = [];
  for (const [name, m] of models) {
    const color = modelColor(name);
    const width = name === 'exact' ? 2 : 1.5;
    mean.push({ label: `${name} x`, data: m.mean_x, color, dash: X, width }, { label: `${name} y`, data: m.mean_y, color, dash: Y, width });
    sd.push({ label: `${name} x`, data: sqrtAll(m.var_x), color, dash: X, width }, { label: `${name} y`, data: sqrtAll(m.var_y), color, dash: Y, width });
    // The paper's model has no covariance (null): skip it rather than draw a false zero.
    if (m.cov_xy) cov.push({ label: name, data: m.cov_xy, color, width });
  }
  const signed = log ? 'symlog' : 'linear';
  return {
    mean: lineChart(els.mean, { title: 'Mean error', x, series: mean, scale: signed, yLabel: 'm', name: 'mean-error' }),
    sd: lineChart(els.sd, { title: 'Standard deviation of the error', x, series: sd, scale: log ? 'log' : 'linear', yLabel: 'm', name: 'error-sd' }),
    cov: cov.length ? lineChart(els.cov, { title: 'Covariance of x and y errors', x, series: cov, scale: signed, yLabel: 'm²', name: 'error-covariance' }) : null,
  };
}
