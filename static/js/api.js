// Talking to the driftcast API: JSON in, JSON or problem+json out.
//
// URLs are relative to the page, so the page also works when served under a path prefix.

/** An API error carrying the RFC 9457 problem document (with its field `errors`). */
export class ProblemError extends Error {
  constructor(problem, status) {
    super(problem?.detail || problem?.title || `HTTP ${status}`);
    this.problem = problem || { status, title: `HTTP ${status}`, detail: `HTTP ${status}` };
    this.status = status;
  }
}

export function apiUrl(path) {
  return new URL(path.replace(/^\//, ''), document.baseURI).toString();
}

/** A ws:// or wss:// URL for an API path (same host as the page). */
export function wsUrl(path) {
  const u = new URL(path.replace(/^\//, ''), document.baseURI);
  u.protocol = u.protocol === 'https:' ? 'wss:' : 'ws:';
  return u.toString();
}

async function readResponse(res) {
  const text = await res.text();
  let body = null;
  try {
    body = text ? JSON.parse(text) : null;
  } catch {
    body = null; // not JSON: fall back to the status line below
  }
  if (!res.ok) {
    throw new ProblemError(body && typeof body === 'object' ? body : { status: res.status, title: res.statusText, detail: text.slice(0, 300) || res.statusText }, res.status);
  }
  return { body, text };
}

/** POST a JSON body (an object, or an already-serialised string). Returns `{ body, text }`. */
export async function postJson(path, payload, { signal } = {}) {
  const res = await fetch(apiUrl(path), {
    method: 'POST',
    headers: { 'content-type': 'application/json', accept: 'application/json' },
    body: typeof payload === 'string' ? payload : JSON.stringify(payload),
    signal,
  });
  return readResponse(res);
}

export async function getJson(path, { signal } = {}) {
  const res = await fetch(apiUrl(path), { headers: { accept: 'application/json' }, signal });
  return readResponse(res);
}

export async function deleteJson(path) {
  const res = await fetch(apiUrl(path), { method: 'DELETE', headers: { accept: 'application/json' } });
  return readResponse(res);
}
