// The fleet panel: vehicles streaming odometry, live from GET /v1/vehicles/events.
//
// Written against the fleet API's documented shape but defensively: every field is optional,
// and unknown message types are ignored, so a newer server does not break the page.

import { getJson, wsUrl } from './api.js';
import { labelCells } from './tables.js';

const MAX_BACKOFF_MS = 30000;

/** Vehicle id, whatever the server calls it. */
const idOf = (v) => v?.vehicle_id ?? v?.id ?? null;

/** The drift radius: the lead (exact) model's ellipse semi-major axis, wherever it sits. */
export function driftRadius(v) {
  const direct = v?.moments?.semi_major ?? v?.semi_major ?? v?.drift_radius ?? v?.moments?.ellipse?.semi_major;
  if (typeof direct === 'number') return { value: direct, model: v?.moments?.model, confidence: v?.moments?.confidence };
  // e.g. {models: {exact: {ellipse: {semi_major}}}}
  const models = v?.models ?? v?.moments?.models;
  if (models && typeof models === 'object') {
    const name = 'exact' in models ? 'exact' : Object.keys(models)[0];
    const m = models[name];
    const value = m?.semi_major ?? m?.ellipse?.semi_major;
    if (typeof value === 'number') return { value, model: name, confidence: m?.ellipse?.confidence ?? m?.confidence };
  }
  return null;
}

/** "exceeded" / "ok" / null from whichever alert field exists. */
export function alertState(v) {
  if (typeof v?.alert_exceeded === 'boolean') return v.alert_exceeded ? 'exceeded' : 'ok';
  const a = v?.alert;
  if (a == null) return null;
  if (typeof a === 'boolean') return a ? 'exceeded' : 'ok';
  if (typeof a === 'string') return a;
  if (typeof a === 'object') {
    if (typeof a.exceeded === 'boolean') return a.exceeded ? 'exceeded' : 'ok';
    return a.state ?? a.level ?? JSON.stringify(a);
  }
  return String(a);
}

function updatedAt(v) {
  const ms = v?.updated_unix_ms ?? v?.updated_at_ms ?? (v?.updated_at ? Date.parse(v.updated_at) : null);
  return Number.isFinite(ms) ? new Date(ms).toLocaleTimeString() : '—';
}

export class FleetPanel {
  constructor($) {
    this.$ = $;
    this.vehicles = new Map();
    this.backoff = 1000;
    this.socket = null;
    $('fleet-retry').addEventListener('click', () => this.start());
  }

  status(text) {
    this.$('fleet-status').textContent = text;
  }

  /** Probe GET /v1/vehicles first: a server without the fleet API gets a message, not a socket loop. */
  async start() {
    this.$('fleet-retry').hidden = true;
    clearTimeout(this.timer);
    try {
      const { body } = await getJson('v1/vehicles');
      this.replaceAll(Array.isArray(body) ? body : body?.vehicles ?? []);
    } catch (e) {
      if (e.status === 404) {
        this.available = false;
        this.status('This server has no fleet API (GET /v1/vehicles answered 404).');
        this.$('fleet-retry').hidden = false;
        return;
      }
      this.status(`Fleet list failed: ${e.message}; retrying…`);
      return this.retryLater();
    }
    this.available = true;
    this.connect();
  }

  connect() {
    const socket = new WebSocket(wsUrl('v1/vehicles/events'));
    this.socket = socket;
    socket.onopen = () => {
      this.backoff = 1000;
      this.status('Live.');
    };
    socket.onmessage = (msg) => {
      let ev;
      try {
        ev = JSON.parse(msg.data);
      } catch {
        return;
      }
      if (ev.type === 'snapshot' && Array.isArray(ev.vehicles)) this.replaceAll(ev.vehicles);
      else if (ev.type === 'vehicle' && ev.vehicle) this.upsert(ev.vehicle);
      else if (ev.type === 'vehicle_removed') this.remove(ev.vehicle_id ?? idOf(ev.vehicle));
    };
    // Any close (server restart, network): reconnect with exponential backoff; the snapshot
    // sent on connect brings the table back in sync.
    socket.onclose = () => {
      if (this.socket !== socket) return;
      this.socket = null;
      this.retryLater();
    };
  }

  retryLater() {
    const wait = this.backoff;
    this.backoff = Math.min(this.backoff * 2, MAX_BACKOFF_MS);
    this.status(`Disconnected; reconnecting in ${Math.round(wait / 1000)} s…`);
    this.timer = setTimeout(() => (this.available ? this.connect() : this.start()), wait);
  }

  replaceAll(list) {
    this.vehicles.clear();
    for (const v of list) if (idOf(v) != null) this.vehicles.set(idOf(v), v);
    this.render();
  }

  upsert(v) {
    if (idOf(v) == null) return;
    this.vehicles.set(idOf(v), v);
    this.render();
  }

  remove(id) {
    this.vehicles.delete(id);
    this.render();
  }

  render() {
    const tbody = this.$('fleet').tBodies[0];
    const ids = [...this.vehicles.keys()].sort();
    if (!ids.length) {
      const tr = document.createElement('tr');
      const td = document.createElement('td');
      td.colSpan = 6;
      td.textContent = 'No vehicles.';
      tr.append(td);
      tbody.replaceChildren(tr);
      return;
    }
    tbody.replaceChildren(...ids.map((id) => {
      const v = this.vehicles.get(id);
      const tr = document.createElement('tr');
      tr.dataset.vehicleId = id;
      const r = driftRadius(v);
      const alert = alertState(v);
      const cells = [
        ['th', String(id)],
        ['td', v.connected == null ? '—' : v.connected ? '● yes' : '○ no'],
        ['td num', v.last_seq ?? v.seq ?? '—'],
        ['td num', r ? `${r.value.toPrecision(3)}${r.model && r.model !== 'exact' ? ` (${r.model})` : ''}` : '—'],
        [alert === 'exceeded' ? 'td alert-on' : 'td', alert === 'exceeded' ? '⚠ radius exceeded' : alert ?? '—'],
        ['td', updatedAt(v)],
      ];
      for (const [kind, text] of cells) {
        const [tag, cls] = kind.split(' ');
        const el = document.createElement(tag);
        if (tag === 'th') el.scope = 'row';
        if (cls) el.className = cls;
        el.textContent = String(text);
        tr.append(el);
      }
      return tr;
    }));
    labelCells(this.$('fleet'));
  }
}
