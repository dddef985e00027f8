// The honesty panel: how often each model's ellipse holds the real error over outage windows
// of the loaded trajectory (POST /v1/evaluations), against the window length, with bounds.

import { postJson } from './api.js';
import { clearChart, lineChart } from './charts.js';
import { modelColor } from './colors.js';
import { labelCells } from './tables.js';

/** "2, 5, 10" → [2, 5, 10]; anything else is sent as typed, for the server to judge. */
export function parseLengths(text) {
  const parts = text.split(/[\s,;]+/).filter(Boolean);
  const numbers = parts.map(Number);
  return numbers.every(Number.isFinite) ? numbers : parts;
}

export class HonestyPanel {
  constructor($) {
    this.$ = $;
    this.report = null;
    this.body = null;
    this.sequence = 0;
    $('honesty-level').addEventListener('change', () => this.render());
  }

  /** No reference track: nothing to judge against. */
  unavailable(why) {
    this.sequence++;
    this.report = null;
    this.$('honesty-status').textContent = why;
    this.$('honesty-error').hidden = true;
    this.showWarnings([]);
    clearChart(this.$('chart-honesty'));
    this.table([]);
  }

  /** Evaluate `models` with `noise` on `trajectory` (which must carry a reference track). */
  async evaluate({ trajectory, noise, models }) {
    const seq = ++this.sequence;
    const status = this.$('honesty-status');
    this.$('honesty-error').hidden = true;
    status.textContent = 'Evaluating…';
    this.showWarnings([]);
    const body = { trajectories: [trajectory], noise, models, window_lengths_s: parseLengths(this.$('honesty-lengths').value) };
    const t0 = performance.now();
    const { body: report } = await postJson('v1/evaluations', body);
    if (seq !== this.sequence) return null; // a newer trajectory has been loaded meanwhile
    this.body = body;
    this.report = report;
    const skipped = report.skipped.reduce((n, s) => n + Object.values(s.reasons).reduce((a, b) => a + b, 0), 0);
    const lengths = body.window_lengths_s;
    const empty = Array.isArray(lengths) ? lengths.filter((L) => Object.values(report.models).every((rows) => !rows.find((r) => r.length_s === L)?.count)) : [];
    status.textContent = `${report.windows} windows judged, ${skipped} skipped, in ${Math.round(performance.now() - t0)} ms.` +
      (empty.length ? ` No window of ${empty.join(', ')} s fits in this trajectory.` : '');
    this.showWarnings(report.warnings ?? []);
    this.render();
    return report;
  }

  /** The server's reasons why this report may mean nothing (e.g. ground truth against itself). */
  showWarnings(warnings) {
    const list = this.$('honesty-warnings');
    list.replaceChildren(...warnings.map((w) => Object.assign(document.createElement('li'), { textContent: `Warning: ${w}` })));
    list.hidden = warnings.length === 0;
  }

  render() {
    const r = this.report;
    if (!r) return;
    const level = Number(this.$('honesty-level').value);
    const lengths = this.body.window_lengths_s;
    const series = [];
    const bands = [];
    const at = (rows, pick) => lengths.map((L) => {
      const row = rows.find((x) => x.length_s === L);
      const c = row?.coverage.find((x) => x.level === level);
      return row?.count && c ? pick(c, row) : null;
    });
    const models = Object.entries(r.models).sort(([a], [b]) => (a === 'exact') - (b === 'exact'));
    // The honest band of the first model (it depends on the count only, the same for all).
    const first = models[0]?.[1] ?? [];
    series.push(
      { label: `honest ${Math.round(level * 100)} % band, upper`, data: at(first, (c) => 100 * c.honest_band[1]), color: 'rgba(34,34,34,0.3)', width: 1, unit: '%' },
      { label: `honest ${Math.round(level * 100)} % band, lower`, data: at(first, (c) => 100 * c.honest_band[0]), color: 'rgba(34,34,34,0.3)', width: 1, unit: '%' },
    );
    bands.push([0, 1, 'rgba(34,34,34,0.10)']);
    for (const [name, rows] of models) {
      const color = modelColor(name);
      const i = series.length;
      series.push(
        { label: `${name} coverage`, data: at(rows, (c) => 100 * c.fraction), color, width: name === 'exact' ? 2.5 : 2, unit: '%' },
        { label: `${name} 95 % bound, upper`, data: at(rows, (c) => 100 * c.ci95[1]), color, dash: [3, 3], width: 1, unit: '%' },
        { label: `${name} 95 % bound, lower`, data: at(rows, (c) => 100 * c.ci95[0]), color, dash: [3, 3], width: 1, unit: '%' },
      );
      bands.push([i + 1, i + 2, `${color}1a`]);
    }
    lineChart(this.$('chart-honesty'), {
      title: `Windows inside the ${Math.round(level * 100)} % ellipse`,
      x: lengths,
      xScale: 'log',
      series,
      bands,
      yLabel: '%',
      xLabel: 'window length',
      xUnit: 's',
      points: true,
      name: 'honesty-coverage',
    });
    this.table(models.flatMap(([name, rows]) => rows.filter((row) => row.count > 0).map((row) => ({ name, row, c: row.coverage.find((x) => x.level === level) }))));
  }

  table(rows) {
    const tbody = this.$('honesty-table').tBodies[0];
    if (!rows.length) {
      const tr = document.createElement('tr');
      const td = document.createElement('td');
      td.colSpan = 5;
      td.textContent = 'No report yet.';
      tr.append(td);
      tbody.replaceChildren(tr);
      return;
    }
    const pct = (v) => `${(100 * v).toFixed(0)} %`;
    tbody.replaceChildren(...rows.map(({ name, row, c }) => {
      const tr = document.createElement('tr');
      tr.dataset.model = name;
      tr.dataset.length = String(row.length_s);
      const cells = [
        ['th', name],
        ['td num', `${row.length_s} s`],
        ['td num', String(row.count)],
        ['td num', row.count && c ? `${c.inside}/${row.count} = ${pct(c.fraction)} [${pct(c.ci95[0])}, ${pct(c.ci95[1])}]` : '—'],
        ['td num', row.count ? Number(row.median_nees).toPrecision(3) : '—'],
      ];
      for (const [kind, text] of cells) {
        const [tag, cls] = kind.split(' ');
        const el = document.createElement(tag);
        if (tag === 'th') el.scope = 'row';
        if (cls) el.className = cls;
        el.textContent = text;
        tr.append(el);
      }
      return tr;
    }));
    labelCells(this.$('honesty-table'));
  }
}
