// The Monte Carlo panel: launch a job, follow its WebSocket, draw MC against the models.

import { deleteJson, getJson, postJson, wsUrl } from './api.js';
import { clearChart, lineChart, sqrtAll } from './charts.js';
import { MC_COLOR, modelColor } from './colors.js';
import { labelCells } from './tables.js';

const Z95 = 1.96;
const fmtInt = new Intl.NumberFormat('en');

function fmtRate(r) {
  if (!(r > 0)) return '';
  const units = [[1e9, 'G'], [1e6, 'M'], [1e3, 'k']];
  const [d, u] = units.find(([d]) => r >= d) || [1, ''];
  return `${(r / d).toPrecision(3)} ${u}sample-steps/s`;
}

function fmtEta(s) {
  if (s == null || !Number.isFinite(s)) return '';
  if (s < 1) return 'ETA < 1 s';
  if (s < 120) return `ETA ${Math.round(s)} s`;
  return `ETA ${Math.round(s / 60)} min`;
}

/** The u64 seed as the server wrote it: JSON numbers past 2⁵³ lose digits in JS. */
export function rawSeed(text) {
  return /"seed"\s*:\s*(\d+)/.exec(text)?.[1] ?? null;
}

export class MonteCarloPanel {
  /** `reference()`: the page's last prediction, drawn as the target of the live chart. */
  constructor($, onChange, reference = () => null) {
    this.$ = $;
    this.onChange = onChange; // called with (job view or event) so app.js can expose it
    this.reference = reference;
    this.live = [];
    this.job = null;
    this.socket = null;
    this.pollTimer = null;
    this.result = null;
    const redraw = () => {
      if (this.live.length) this.drawLive();
      if (this.result) this.drawCurves();
    };
    $('mc-axis').addEventListener('change', redraw);
    $('mc-log-scale').addEventListener('change', redraw);
    $('cancel').addEventListener('click', () => this.cancel());
  }

  /** POST the job (body is the serialised request) and start watching it. */
  async launch(bodyText) {
    this.stopWatching();
    this.result = null;
    this.live = [];
    clearChart(this.$('chart-mc-live'));
    this.setProgress(0, 1, 'Submitting…');
    const { body, text } = await postJson('v1/jobs', bodyText);
    this.job = body;
    this.seedText = rawSeed(text) ?? String(body.seed);
    this.$('cancel').disabled = false;
    this.setProgress(0, body.runs, `Queued: job ${body.id}, seed ${this.seedText}`);
    this.onChange?.({ job: body });
    this.watch(body);
    return body;
  }

  watch(job) {
    const url = wsUrl(job.links?.events || `v1/jobs/${job.id}/events`);
    let ended = false;
    const socket = new WebSocket(url);
    this.socket = socket;
    socket.onmessage = (msg) => {
      let ev;
      try {
        ev = JSON.parse(msg.data);
      } catch {
        return;
      }
      this.onEvent(ev);
      if (['succeeded', 'failed', 'cancelled'].includes(ev.type)) ended = true;
    };
    // A socket that drops before the final message (proxy, restart): fall back to polling.
    socket.onclose = () => {
      if (this.socket === socket) this.socket = null;
      if (!ended && this.job?.id === job.id) this.poll(job);
    };
  }

  poll(job) {
    clearTimeout(this.pollTimer);
    this.pollTimer = setTimeout(async () => {
      try {
        const { body } = await getJson(job.links?.self || `v1/jobs/${job.id}`);
        const p = body.progress || {};
        this.onEvent({ type: ['succeeded', 'failed', 'cancelled'].includes(body.status) ? body.status : 'progress', ...p, status: body.status, error: body.error }, body);
        if (!['succeeded', 'failed', 'cancelled'].includes(body.status)) this.poll(job);
      } catch (e) {
        this.setProgress(0, 1, `Lost the job: ${e.message}`);
      }
    }, 1000);
  }

  async onEvent(ev, view = null) {
    const total = ev.runs_total ?? this.job?.runs ?? 1;
    const done = ev.runs_done ?? 0;
    if (ev.type === 'snapshot' || ev.type === 'progress') {
      const pct = total ? Math.floor((100 * done) / total) : 0;
      const parts = [`${fmtInt.format(done)} / ${fmtInt.format(total)} runs (${pct} %)`, fmtRate(ev.sample_steps_per_s), fmtEta(ev.eta_s)];
      this.setProgress(done, total, parts.filter(Boolean).join(' · '));
      if (ev.partial) this.addLivePoint(ev.partial);
      return;
    }
    this.$('cancel').disabled = true;
    if (ev.type === 'succeeded') {
      this.setProgress(total, total, `Fetching the result…`);
      const full = view?.result ? view : (await getJson(ev.result_url || this.job.links.self)).body;
      this.result = full.result;
      this.setProgress(total, total, `Done: ${fmtInt.format(total)} / ${fmtInt.format(total)} runs (100 %), seed ${this.seedText}`);
      this.drawCurves();
      this.drawVerdicts();
      this.onChange?.({ job: full });
    } else {
      this.setProgress(done, total, `Job ${ev.type}${ev.error ? `: ${ev.error}` : ''} after ${fmtInt.format(done)} runs`);
      this.onChange?.({ job: { ...this.job, status: ev.type } });
    }
  }

  setProgress(value, max, text) {
    const bar = this.$('mc-progress');
    bar.max = Math.max(1, max);
    bar.value = Math.min(value, bar.max);
    this.$('mc-progress-text').textContent = text;
  }

  async cancel() {
    if (!this.job) return;
    try {
      await deleteJson(`v1/jobs/${this.job.id}`);
    } catch (e) {
      this.$('mc-progress-text').textContent = `Cancel failed: ${e.message}`;
    }
  }

  stopWatching() {
    clearTimeout(this.pollTimer);
    const s = this.socket;
    this.socket = null;
    this.job = null;
    s?.close();
  }

  /**
   * One progress event's partial moments (the last step, all runs so far): the MC sd there with
   * its 95 % band against the runs done, and the prediction's sd at that step, so the band is
   * seen closing around the model as runs accumulate.
   */
  addLivePoint(partial) {
    if (!(partial.runs > 1) || this.live.at(-1)?.runs === partial.runs) return;
    this.live.push(partial);
    this.drawLive();
  }

  drawLive() {
    const axis = this.$('mc-axis').value;
    const pts = this.live;
    const x = pts.map((p) => p.runs);
    const sd = pts.map((p) => Math.sqrt(Math.max(p[`var_${axis}`], 0)));
    const half = pts.map((p) => Z95 / Math.sqrt(2 * (p.runs - 1)));
    const series = [
      { label: 'Monte Carlo sd, last step', data: sd, color: MC_COLOR, width: 2 },
      { label: 'MC 95 % upper', data: sd.map((v, i) => v * (1 + half[i])), color: 'rgba(34,34,34,0.35)', width: 1 },
      { label: 'MC 95 % lower', data: sd.map((v, i) => v * (1 - half[i])), color: 'rgba(34,34,34,0.35)', width: 1 },
    ];
    const p = this.reference();
    const step = pts.at(-1).step;
    const at = p?.step ? p.step.indexOf(step) : -1;
    if (at >= 0) {
      for (const [name, m] of Object.entries(p.models)) {
        const v = m[`var_${axis}`]?.[at];
        if (Number.isFinite(v)) series.push({ label: `${name} (prediction)`, data: x.map(() => Math.sqrt(v)), color: modelColor(name), dash: [6, 4], width: 1.5 });
      }
    }
    this.charts = this.charts || {};
    this.charts.live = lineChart(this.$('chart-mc-live'), {
      title: `sd of the ${axis} error at step ${step} as runs accumulate`,
      x,
      series,
      bands: [[1, 2, 'rgba(34,34,34,0.15)']],
      scale: this.$('mc-log-scale').checked ? 'log' : 'linear',
      yLabel: 'm',
      xLabel: 'runs',
      name: 'monte-carlo-live',
    });
  }

  /** Models' and MC's mean and sd on one axis, with the MC 95 % bands. */
  drawCurves() {
    const r = this.result;
    const axis = this.$('mc-axis').value;
    const R = r.runs;
    const mc = r.monte_carlo;
    const mcMean = mc[`mean_${axis}`];
    const mcVar = mc[`var_${axis}`];
    const mcSd = sqrtAll(mcVar);
    // Standard error of the MC mean: sqrt(var / R). Of the MC sd (normal approximation):
    // sd / sqrt(2(R − 1)).
    const meanHalf = mcVar.map((v) => Z95 * Math.sqrt(Math.max(v, 0) / R));
    const sdRel = Z95 / Math.sqrt(2 * (R - 1));
    const mean = [];
    const sd = [];
    const models = Object.entries(r.models).sort(([a], [b]) => (a === 'exact') - (b === 'exact'));
    for (const [name, m] of models) {
      const width = name === 'exact' ? 2 : 1.5;
      mean.push({ label: name, data: m[`mean_${axis}`], color: modelColor(name), width });
      sd.push({ label: name, data: sqrtAll(m[`var_${axis}`]), color: modelColor(name), width });
    }
    const band = 'rgba(34,34,34,0.15)';
    const k = mean.length;
    mean.push(
      { label: `Monte Carlo (${fmtInt.format(R)} runs)`, data: mcMean, color: MC_COLOR, width: 2 },
      { label: 'MC 95 % upper', data: mcMean.map((v, i) => v + meanHalf[i]), color: 'rgba(34,34,34,0.35)', width: 1 },
      { label: 'MC 95 % lower', data: mcMean.map((v, i) => v - meanHalf[i]), color: 'rgba(34,34,34,0.35)', width: 1 },
    );
    sd.push(
      { label: `Monte Carlo (${fmtInt.format(R)} runs)`, data: mcSd, color: MC_COLOR, width: 2 },
      { label: 'MC 95 % upper', data: mcSd.map((v) => (v == null ? null : v * (1 + sdRel))), color: 'rgba(34,34,34,0.35)', width: 1 },
      { label: 'MC 95 % lower', data: mcSd.map((v) => (v == null ? null : v * (1 - sdRel))), color: 'rgba(34,34,34,0.35)', width: 1 },
    );
    const x = r.step;
    // Log by default: the paper's bound is tens of times the exact sd and would flatten it.
    const log = this.$('mc-log-scale').checked;
    this.charts = {
      mean: lineChart(this.$('chart-mc-mean'), { title: `Mean ${axis} error: models vs Monte Carlo`, x, series: mean, bands: [[k + 1, k + 2, band]], scale: log ? 'symlog' : 'linear', yLabel: 'm', name: 'monte-carlo-mean' }),
      sd: lineChart(this.$('chart-mc-sd'), { title: `sd of the ${axis} error: models vs Monte Carlo`, x, series: sd, bands: [[k + 1, k + 2, band]], scale: log ? 'log' : 'linear', yLabel: 'm', name: 'monte-carlo-sd' }),
    };
  }

  drawVerdicts() {
    const tbody = this.$('verdicts').tBodies[0];
    const rows = Object.entries(this.result.comparison || {}).map(([name, c]) => {
      const s = c.summary || {};
      const tr = document.createElement('tr');
      tr.dataset.model = name;
      const cell = (text, cls) => {
        const td = document.createElement(cls === 'th' ? 'th' : 'td');
        if (cls === 'th') td.scope = 'row';
        else if (cls) td.className = cls;
        td.textContent = text;
        return td;
      };
      const n = (v, d = 3) => (v == null || !Number.isFinite(v) ? '—' : Number(v).toPrecision(d));
      const verdict = s.verdict ?? '—';
      const ok = /^consistent/i.test(verdict);
      tr.append(
        cell(name, 'th'),
        cell(verdict, ok ? 'verdict-ok' : 'verdict-bad'),
        cell(n(s.max_abs_z_mean), 'num'),
        cell(n(s.rms_log_var_ratio), 'num'),
        cell(n(s.mean_var_ratio), 'num'),
        cell(s.share_inside_95 == null ? '—' : `${(100 * s.share_inside_95).toFixed(1)} %`, 'num'),
      );
      return tr;
    });
    tbody.replaceChildren(...rows);
    labelCells(this.$('verdicts'));
  }
}
