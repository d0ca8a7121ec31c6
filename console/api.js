// The console's one way to the pvfleet API: the bearer token from sessionStorage on every
// request, RFC 9457 problems turned into errors that say what went wrong.

const KEY = 'pvfleet.token';

/** The token entered this session, or null. */
export function token() {
  return sessionStorage.getItem(KEY);
}

/** Keeps the token for this tab's session (never in localStorage: it leaves with the tab). */
export function setToken(t) {
  sessionStorage.setItem(KEY, t.trim());
}

/** Forgets the token. */
export function clearToken() {
  sessionStorage.removeItem(KEY);
}

/** An API refusal: the HTTP status and the problem document's title, detail and fields. */
export class ApiError extends Error {
  constructor(status, problem, fallback) {
    super((problem && problem.detail) || fallback);
    this.status = status;
    this.problem = problem;
    this.title = (problem && problem.title) || `HTTP ${status}`;
  }
}

/** The ApiError of a refused answer, with its problem document when it has one. */
async function refusal(r) {
  let problem = null;
  try { problem = await r.json(); } catch (_) { /* not a problem document */ }
  return new ApiError(r.status, problem, `${r.status} ${r.statusText}`);
}

/**
 * Calls the API: `path` from the site root, JSON in and out. Returns `{data, etag}`;
 * throws ApiError on a refusal. `opts.signal` cancels it.
 */
export async function api(path, opts = {}) {
  const headers = { Accept: 'application/json', ...(opts.headers || {}) };
  const t = token();
  if (t) headers.Authorization = `Bearer ${t}`;
  let body;
  if (opts.json !== undefined) {
    headers['Content-Type'] = 'application/json';
    body = JSON.stringify(opts.json);
  }
  let r;
  try {
    r = await fetch(path, { method: opts.method || 'GET', headers, body, signal: opts.signal });
  } catch (e) {
    if (e.name === 'AbortError') throw e;
    throw new ApiError(0, null, 'The pvfleet service cannot be reached. Check the connection and try again.');
  }
  if (!r.ok) throw await refusal(r);
  const data = r.status === 204 ? null : await r.json();
  return { data, etag: r.headers.get('ETag') };
}

/** Fetches `path` with the token and saves it as `filename` (the token stays out of URLs). */
export async function download(path, filename) {
  const r = await fetch(path, { headers: { Authorization: `Bearer ${token()}` } });
  if (!r.ok) throw await refusal(r);
  const blob = await r.blob();
  const url = URL.createObjectURL(blob);
  const a = document.createElement('a');
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
  return blob.size;
}

/** A query string of the non-empty entries of `params`. */
export function query(params) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) {
    if (v !== undefined && v !== null && v !== '') q.set(k, v);
  }
  const s = q.toString();
  return s ? `?${s}` : '';
}

/** A path segment, encoded. */
export function seg(s) {
  return encodeURIComponent(s);
}
