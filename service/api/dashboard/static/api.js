// REST client of the dashboard: the same API any other client uses, with the operator's key.
//
// The key lives in sessionStorage (this tab only, gone when it closes). Every failed call
// throws an ApiError whose message is the server's {"detail": ...} text.

const KEY_STORAGE = "stillpoint.apiKey";

export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

export function getKey() {
  return sessionStorage.getItem(KEY_STORAGE) || "";
}

export function setKey(key) {
  if (key) sessionStorage.setItem(KEY_STORAGE, key);
  else sessionStorage.removeItem(KEY_STORAGE);
}

async function errorMessage(resp) {
  let detail = "";
  try {
    const body = await resp.json();
    detail = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail);
  } catch {
    detail = resp.statusText;
  }
  if (resp.status === 401) {
    return `API key rejected (HTTP 401): ${detail}. Enter the key configured on the server.`;
  }
  return `HTTP ${resp.status}: ${detail}`;
}

// One call. `mutating` calls carry the X-API-Key header and refuse to go out without a key.
export async function call(method, path, { body, mutating = false } = {}) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const key = getKey();
  if (mutating && !key) {
    throw new ApiError(401, "No API key: enter the service's API key at the top right first.");
  }
  // reads carry the key too: off loopback they need the viewer or operator key
  if (key) headers["X-API-Key"] = key;
  let resp;
  try {
    resp = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
    });
  } catch (err) {
    throw new ApiError(0, `Service unreachable (${err.message}).`);
  }
  if (!resp.ok) throw new ApiError(resp.status, await errorMessage(resp));
  if (resp.status === 204) return null;
  return resp.json();
}

export const api = {
  config: () => call("GET", "/dashboard/config.json"),
  checkKey: () => call("GET", "/dashboard/auth", { mutating: true }),
  listFeeds: () => call("GET", "/feeds"),
  getFeed: (id) => call("GET", `/feeds/${encodeURIComponent(id)}`),
  stats: (id) => call("GET", `/feeds/${encodeURIComponent(id)}/stats`),
  history: (id, since) =>
    call("GET", `/feeds/${encodeURIComponent(id)}/history` + (since == null ? "" : `?since=${since}`)),
  createFeed: (spec) => call("POST", "/feeds", { body: spec, mutating: true }),
  updateFeed: (id, patch) =>
    call("PATCH", `/feeds/${encodeURIComponent(id)}`, { body: patch, mutating: true }),
  deleteFeed: (id) => call("DELETE", `/feeds/${encodeURIComponent(id)}`, { mutating: true }),
  resetReference: (id) =>
    call("POST", `/feeds/${encodeURIComponent(id)}/reference`, { mutating: true }),
  listJobs: () => call("GET", "/jobs"),
  recordings: () => call("GET", "/jobs/recordings"),
  createJob: (request) => call("POST", "/jobs", { body: request, mutating: true }),
  cancelJob: (id) => call("POST", `/jobs/${encodeURIComponent(id)}/cancel`, { mutating: true }),
  jobResult: (id) => call("GET", `/jobs/${encodeURIComponent(id)}/result`),
};
