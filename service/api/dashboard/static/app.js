// Stillpoint operator dashboard: feed list, live raw/stabilized video, plots and controls.
// Plain ES modules, no build step. All changes go through the REST API with the operator's key.

import { api, ApiError, getKey, setKey } from "./api.js";
import { JobsPanel } from "./jobs.js";
import { FeedPlots } from "./plots.js";
import { MjpegView } from "./stream.js";

const POLL_MS = 1000;
// Frames/s asked of each stream; the page URL may override it: /?fps=25 (1..60).
const STREAM_FPS = (() => {
  const asked = Number(new URLSearchParams(location.search).get("fps"));
  return Number.isFinite(asked) && asked >= 1 && asked <= 60 ? asked : 15;
})();

const $ = (id) => document.getElementById(id);

const state = {
  config: null,
  feeds: [], // FeedOut objects from GET /feeds
  stats: {}, // id -> FeedStats
  selected: null, // feed id
  spec: null, // FeedOut of the selected feed, as last loaded
};

// ---------------------------------------------------------------- banner

let bannerTimer = null;

function banner(message, kind = "error") {
  const el = $("banner");
  el.dataset.kind = kind;
  $("banner-text").textContent = message;
  el.hidden = false;
  clearTimeout(bannerTimer);
  if (kind === "info") bannerTimer = setTimeout(() => (el.hidden = true), 4000);
}

function reportError(err) {
  banner(err instanceof ApiError ? err.message : `Unexpected error: ${err}`, "error");
  if (err instanceof ApiError && err.status === 401) setKeyStatus("rejected");
}

// Run a control action: disable its button while in flight, report the outcome.
async function act(button, fn, success) {
  button.disabled = true;
  try {
    await fn();
    if (success) banner(success, "info");
    if (getKey()) setKeyStatus("accepted");
  } catch (err) {
    reportError(err);
  } finally {
    button.disabled = false;
  }
}

// ---------------------------------------------------------------- API key

function setKeyStatus(status) {
  const el = $("key-status");
  const text = { unset: "no key", checking: "checking…", accepted: "key accepted", rejected: "key rejected" };
  const cls = { unset: "badge-muted", checking: "badge-muted", accepted: "badge-ok", rejected: "badge-bad" };
  el.dataset.state = status;
  el.textContent = text[status];
  el.className = `badge ${cls[status]}`;
}

async function checkKey() {
  if (!getKey()) return setKeyStatus("unset");
  setKeyStatus("checking");
  try {
    await api.checkKey();
    setKeyStatus("accepted");
  } catch (err) {
    reportError(err);
    if (!(err instanceof ApiError && err.status === 401)) setKeyStatus("unset");
  }
}

// ---------------------------------------------------------------- feed list

const fmt = (v, digits = 1, unit = "") => (v == null ? "–" : `${Number(v).toFixed(digits)}${unit}`);

function lockOf(stats) {
  // a failed feed shows "failed", a stalled one "stalled" (the API says so in stats.lock)
  if (stats && stats.state === "failed") return "failed";
  return stats && stats.lock ? stats.lock : "waiting";
}

function lockBadge(el, lock) {
  el.textContent = lock;
  el.className = `badge lock-${lock}`;
  el.dataset.lock = lock;
}

// Rows are updated in place (keyed by feed id), so a click never lands on a replaced node.
function feedRow(list, id) {
  let li = list.querySelector(`[data-feed-id="${CSS.escape(id)}"]`);
  if (!li) {
    li = document.createElement("li");
    li.dataset.feedId = id;
    li.tabIndex = 0;
    li.setAttribute("role", "button");
    const name = document.createElement("span");
    name.className = "feed-name";
    name.textContent = id;
    const badge = document.createElement("span");
    const line = document.createElement("div");
    line.className = "feed-stats";
    const method = document.createElement("div");
    method.className = "feed-method muted small";
    li.append(name, badge, line, method);
  }
  return li;
}

function renderList() {
  const list = $("feed-list");
  const rows = state.feeds.map((feed) => {
    const s = state.stats[feed.id];
    const li = feedRow(list, feed.id);
    li.className = "feed-item" + (feed.id === state.selected ? " selected" : "");
    li.setAttribute("aria-pressed", String(feed.id === state.selected));
    const [, badge, line, method] = li.children;
    lockBadge(badge, lockOf(s));
    line.textContent = s
      ? `${fmt(s.fps)} fps · ${s.frames_dropped} dropped · ${fmt(s.latency_ms_p50, 1, " ms")} p50`
      : "no stats yet";
    // in a cluster the owning worker process is named (stats.worker; null in-process)
    method.textContent = s && s.worker ? `${feed.engine.method} · ${s.worker}` : feed.engine.method;
    return li;
  });
  const same = rows.length === list.children.length && rows.every((li, i) => list.children[i] === li);
  if (!same) list.replaceChildren(...rows); // adds new rows, drops the rows of deleted feeds
  $("feed-empty").hidden = state.feeds.length > 0;
}

async function refreshFeeds() {
  try {
    state.feeds = await api.listFeeds();
  } catch (err) {
    return banner(err.message, "error");
  }
  const results = await Promise.allSettled(state.feeds.map((f) => api.stats(f.id)));
  const stats = {};
  results.forEach((r, i) => {
    if (r.status === "fulfilled") stats[state.feeds[i].id] = r.value;
  });
  state.stats = stats;
  if (state.selected && !state.feeds.some((f) => f.id === state.selected)) select(null);
  renderList();
  renderDetailStats();
}

// ---------------------------------------------------------------- selected feed

const views = {};
let plots = null;

function renderDetailStats() {
  if (!state.selected) return;
  const s = state.stats[state.selected];
  const lock = lockOf(s);
  lockBadge($("d-lock"), lock);
  lockBadge($("d-lock-video"), lock);
  $("stab-canvas").parentElement.dataset.lock = lock;
  const summary = $("d-summary");
  if (!s) return (summary.textContent = "waiting for stats…");
  const items = [
    ["fps", fmt(s.fps)],
    ["latency p50/p99", `${fmt(s.latency_ms_p50)} / ${fmt(s.latency_ms_p99, 1, " ms")}`],
    ["processed", s.frames_processed],
    ["dropped", s.frames_dropped],
    ["rejected", s.frames_rejected],
    ["reference", s.reference_index ?? "–"],
    ["resets", s.reference_resets],
    ["size", s.width ? `${s.width}×${s.height}` : "–"],
    ["correction", fmt(s.mean_correction_px, 1, " px")],
    ["fd", fmt(s.fd, 2)],
    ["mpvd", fmt(s.mpvd, 2)],
  ];
  if (s.worker) items.push(["worker", s.worker]); // the cluster worker that owns the feed
  const imu = s.imu; // an IMU feed: is the gyro used, how far its samples trail, calibration
  if (imu) {
    items.push(["gyro", imu.in_use ? "in use" : "not covering"]);
    items.push(["IMU lag", imu.lag_s == null ? "–" : fmt(imu.lag_s * 1000, 0, " ms")]);
    const cal = imu.calibration;
    if (cal) {
      items.push(["f", fmt(cal.f_px, 1, " px")]);
      items.push(["t_d", fmt(cal.delay_s * 1000, 2, " ms")]);
      items.push(["t_r", fmt(cal.readout_s * 1000, 2, " ms")]);
      items.push(["calibration", `${cal.updates} updates${cal.frozen ? ", frozen" : ""}`]);
      if (cal.gyro_noise != null) {
        // the gyro's white noise, measured: well above 2.4e-4 (a consumer part), fit it
        items.push(["gyro noise", `${cal.gyro_noise.toExponential(1)} rad/s/√Hz`]);
      }
    }
  }
  summary.replaceChildren(
    ...items.map(([k, v]) => {
      const span = document.createElement("span");
      span.className = "stat";
      span.dataset.stat = k;
      const key = document.createElement("b");
      key.textContent = `${k} `;
      span.append(key, String(v));
      return span;
    }),
  );
  const errors = [
    ["last error", s.last_error],
    ["IMU", imu && imu.last_error],
  ];
  for (const [label, text] of errors) {
    if (!text) continue;
    const err = document.createElement("span");
    err.className = "stat stat-error";
    err.dataset.stat = label;
    err.textContent = `${label}: ${text}`;
    summary.append(err);
  }
}

function fillControls(spec) {
  $("method").value = spec.engine.method;
  for (const [name] of Object.entries(state.config.filter)) {
    const input = $(`filter-${name}`);
    if (input) input.value = spec.engine.filter[name];
  }
}

function streamsFor(id) {
  const base = `/feeds/${encodeURIComponent(id)}/stream.mjpg?fps=${STREAM_FPS}`;
  views.raw.show(`${base}&which=raw`);
  views.stab.show(`${base}&which=stabilized`);
}

async function select(id) {
  state.selected = id;
  state.spec = null;
  $("detail").hidden = id === null;
  $("detail-empty").hidden = id !== null;
  if (id === null) {
    views.raw.stop();
    views.stab.stop();
    return renderList();
  }
  $("d-id").textContent = id;
  streamsFor(id);
  plots.reset();
  plots.render();
  renderList();
  renderDetailStats();
  try {
    state.spec = await api.getFeed(id);
    if (state.selected === id) fillControls(state.spec);
  } catch (err) {
    reportError(err);
  }
  refreshHistory();
}

async function refreshHistory() {
  const id = state.selected;
  if (!id) return;
  try {
    const answer = await api.history(id, plots.lastT);
    if (state.selected === id) plots.append(answer);
  } catch (err) {
    if (!(err instanceof ApiError && err.status === 404)) banner(err.message, "error");
  }
}

// ---------------------------------------------------------------- controls

function buildControls() {
  for (const select of [$("method"), $("add-method")]) {
    select.replaceChildren(
      ...state.config.methods.map((m) => {
        const opt = document.createElement("option");
        opt.value = opt.textContent = m;
        return opt;
      }),
    );
  }
  $("add-method").value = state.config.default_method;
  const fields = $("filter-fields");
  for (const [name, spec] of Object.entries(state.config.filter)) {
    const label = document.createElement("label");
    label.title = spec.description;
    label.textContent = name.replace(/_/g, " ");
    const input = document.createElement("input");
    input.type = "number";
    input.step = "any";
    input.id = `filter-${name}`;
    input.name = name;
    if (spec.minimum != null) input.min = spec.minimum;
    if (spec.maximum != null) input.max = spec.maximum;
    label.append(input);
    fields.append(label);
  }
}

function wireControls() {
  $("key-form").addEventListener("submit", (e) => {
    e.preventDefault();
    setKey($("api-key").value.trim());
    $("banner").hidden = true;
    checkKey();
  });
  $("banner-close").addEventListener("click", () => ($("banner").hidden = true));

  $("feed-list").addEventListener("click", (e) => {
    const li = e.target.closest("[data-feed-id]");
    if (li) select(li.dataset.feedId);
  });
  $("feed-list").addEventListener("keydown", (e) => {
    const li = e.target.closest("[data-feed-id]");
    if (li && (e.key === "Enter" || e.key === " ")) select(li.dataset.feedId);
  });

  $("reset-ref").addEventListener("click", (e) =>
    act(e.currentTarget, () => api.resetReference(state.selected), "Reference reset: the next frame is the new reference."),
  );

  $("method-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const method = $("method").value;
    act($("method-apply"), async () => {
      state.spec = await api.updateFeed(state.selected, { engine: { method } });
    }, `Method set to ${method}.`);
  });

  $("filter-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const filter = {};
    for (const name of Object.keys(state.config.filter)) {
      const raw = $(`filter-${name}`).value;
      if (raw !== "") filter[name] = Number(raw);
    }
    act($("filter-apply"), async () => {
      state.spec = await api.updateFeed(state.selected, { engine: { filter } });
      fillControls(state.spec);
    }, "Filter parameters applied.");
  });

  $("remove-feed").addEventListener("click", (e) => {
    const id = state.selected;
    if (!id || !window.confirm(`Remove feed "${id}"? Its definition is deleted.`)) return;
    act(e.currentTarget, async () => {
      await api.deleteFeed(id);
      await select(null);
      await refreshFeeds();
    }, `Feed ${id} removed.`);
  });

  $("add-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const spec = { id: $("add-id").value.trim(), engine: { method: $("add-method").value } };
    const inputKey = $("add-input").value.trim();
    if (inputKey) spec.input_key = inputKey;
    act($("add-submit"), async () => {
      await api.createFeed(spec);
      $("add-id").value = "";
      $("add-input").value = "";
      await refreshFeeds();
      await select(spec.id);
    }, `Feed ${spec.id} added.`);
  });
}

// ---------------------------------------------------------------- start

async function main() {
  views.raw = new MjpegView($("raw-canvas"), $("raw-nosignal"), $("raw-fps"));
  views.stab = new MjpegView($("stab-canvas"), $("stab-nosignal"), $("stab-fps"));
  plots = new FeedPlots({
    correction: $("plot-correction"),
    inliers: $("plot-inliers"),
    latency: $("plot-latency"),
    quality: $("plot-quality"),
  });
  try {
    state.config = await api.config();
  } catch (err) {
    return banner(`Cannot load the dashboard configuration: ${err.message}`);
  }
  buildControls();
  wireControls();
  $("api-key").value = getKey();
  checkKey();
  await refreshFeeds();
  if (!state.selected && state.feeds.length) await select(state.feeds[0].id);
  // A hidden tab stops its streams (no bandwidth or decoding for nobody); they resume on return.
  document.addEventListener("visibilitychange", () => {
    if (!state.selected) return;
    if (document.hidden) {
      views.raw.stop();
      views.stab.stop();
    } else {
      streamsFor(state.selected);
    }
  });
  setInterval(refreshFeeds, POLL_MS);
  setInterval(refreshHistory, POLL_MS);
  const jobs = new JobsPanel({ act, banner, reportError });
  await jobs.start(POLL_MS);
  document.body.dataset.ready = "true";
}

main();
