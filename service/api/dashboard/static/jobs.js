// Batch jobs of the offline stabilizer: the list with progress, a form to start a job on a
// clip of the recordings folder, and a player showing a finished result beside its input.
// Everything goes through the REST API (/jobs); starting and cancelling need the API key.

import { api, ApiError } from "./api.js";

const $ = (id) => document.getElementById(id);
const ACTIVE = new Set(["queued", "running"]);
const STATE_BADGE = {
  queued: "badge-muted",
  running: "lock-coasting",
  done: "badge-ok",
  failed: "badge-bad",
  cancelled: "badge-muted",
};

const fmt = (v, digits = 3) => (v == null ? "–" : Number(v).toFixed(digits));

export class JobsPanel {
  constructor({ act, banner, reportError }) {
    this.act = act;
    this.banner = banner;
    this.reportError = reportError;
    this.jobs = [];
    this.shown = null; // job id in the player
  }

  async start(pollMs) {
    this.wire();
    await this.loadRecordings();
    await this.refresh();
    setInterval(() => this.refresh(), pollMs);
  }

  wire() {
    $("job-form").addEventListener("submit", (e) => {
      e.preventDefault();
      const input = $("job-clip").value;
      if (!input) return this.banner("Choose a clip of the recordings folder first.");
      const request = { input, options: { complete: $("job-complete").checked } };
      this.act($("job-submit"), async () => {
        await api.createJob(request);
        await this.refresh();
      }, `Job started on ${input}.`);
    });
    $("job-list").addEventListener("click", (e) => {
      const cancel = e.target.closest("[data-cancel]");
      if (cancel) {
        const id = cancel.dataset.cancel;
        return this.act(cancel, async () => {
          await api.cancelJob(id);
          await this.refresh();
        }, `Job ${id} cancelled.`);
      }
      const li = e.target.closest("[data-job-id]");
      if (li && li.dataset.state === "done") this.show(li.dataset.jobId);
    });
    $("jp-play").addEventListener("click", () => this.playBoth());
    $("jp-close").addEventListener("click", () => this.hide());
    // the result follows the input: seeking one seeks the other
    const a = $("jp-input-video");
    const b = $("jp-result-video");
    a.addEventListener("seeked", () => {
      if (Math.abs(a.currentTime - b.currentTime) > 0.1) b.currentTime = a.currentTime;
    });
  }

  async loadRecordings() {
    let rec;
    try {
      rec = await api.recordings();
    } catch (err) {
      if (err instanceof ApiError && err.status === 503) return ($("jobs-section").hidden = true);
      return this.reportError(err);
    }
    const select = $("job-clip");
    select.replaceChildren(
      ...rec.clips.map((c) => {
        const opt = document.createElement("option");
        opt.value = opt.textContent = c;
        return opt;
      }),
    );
    $("job-no-recordings").hidden = rec.configured;
    $("job-submit").disabled = !rec.configured || rec.clips.length === 0;
  }

  async refresh() {
    try {
      this.jobs = await api.listJobs();
    } catch (err) {
      if (err instanceof ApiError && err.status === 503) return;
      return this.banner(err.message, "error");
    }
    this.render();
  }

  row(list, job) {
    let li = list.querySelector(`[data-job-id="${CSS.escape(job.id)}"]`);
    if (!li) {
      li = document.createElement("li");
      li.className = "job-item";
      li.dataset.jobId = job.id;
      const head = document.createElement("div");
      head.className = "job-head";
      const name = document.createElement("span");
      name.className = "job-name";
      const badge = document.createElement("span");
      head.append(name, badge);
      const bar = document.createElement("progress");
      bar.max = 1;
      const line = document.createElement("div");
      line.className = "job-line muted small";
      const actions = document.createElement("div");
      actions.className = "job-actions";
      li.append(head, bar, line, actions);
    }
    return li;
  }

  render() {
    const list = $("job-list");
    const rows = this.jobs.map((job) => {
      const li = this.row(list, job);
      li.dataset.state = job.state;
      li.classList.toggle("selected", job.id === this.shown);
      li.title = job.state === "done" ? "show the result beside its input" : "";
      const [head, bar, line, actions] = li.children;
      head.children[0].textContent = job.input + (job.options.complete ? " · completion" : "");
      const badge = head.children[1];
      badge.textContent = job.state;
      badge.className = `badge ${STATE_BADGE[job.state] || "badge-muted"}`;
      badge.dataset.state = job.state;
      bar.value = job.progress;
      bar.dataset.progress = String(job.progress);
      const pct = `${Math.round(100 * job.progress)} %`;
      if (job.state === "failed") line.textContent = job.error || "failed";
      else if (job.state === "done" && job.result)
        line.textContent = `${job.result.frames} frames in ${job.result.seconds.toFixed(1)} s · click to play`;
      else line.textContent = `${job.stage} · ${pct}`;
      line.classList.toggle("stat-error", job.state === "failed");
      if (ACTIVE.has(job.state) && !actions.querySelector("[data-cancel]")) {
        const cancel = document.createElement("button");
        cancel.type = "button";
        cancel.className = "danger small-button";
        cancel.dataset.cancel = job.id;
        cancel.textContent = "Cancel";
        actions.replaceChildren(cancel);
      } else if (!ACTIVE.has(job.state)) {
        actions.replaceChildren();
      }
      return li;
    });
    const same = rows.length === list.children.length && rows.every((li, i) => list.children[i] === li);
    if (!same) list.replaceChildren(...rows);
    $("job-empty").hidden = this.jobs.length > 0;
  }

  async show(id) {
    let result;
    try {
      result = await api.jobResult(id);
    } catch (err) {
      return this.reportError(err);
    }
    const job = this.jobs.find((j) => j.id === id);
    this.shown = id;
    $("jp-id").textContent = id;
    const badge = $("jp-state");
    badge.textContent = "done";
    badge.className = "badge badge-ok";
    $("jp-input").textContent = job ? job.input : "";
    const m = result.measures;
    const items = [
      ["frames", result.frames],
      ["time", `${result.seconds.toFixed(1)} s`],
      ["CPU per frame", `${((1000 * result.cpu_seconds) / Math.max(1, result.frames)).toFixed(1)} ms`],
      ["Liu stability", fmt(m.liu_stability)],
      ["Liu cropping", fmt(m.liu_cropping)],
      ["distortion", fmt(m.liu_distortion)],
      ["Stability Rate", fmt(m.stability_rate)],
    ];
    $("jp-summary").replaceChildren(
      ...items.map(([k, v]) => {
        const span = document.createElement("span");
        span.className = "stat";
        const key = document.createElement("b");
        key.textContent = `${k} `;
        span.append(key, String(v));
        return span;
      }),
    );
    $("jp-input-video").src = result.input || "";
    $("jp-result-video").src = result.video;
    $("jp-report").href = result.report;
    $("job-player").hidden = false;
    this.render();
    $("job-player").scrollIntoView({ block: "nearest" });
  }

  hide() {
    this.shown = null;
    for (const id of ["jp-input-video", "jp-result-video"]) {
      const v = $(id);
      v.pause();
      v.removeAttribute("src");
      v.load();
    }
    $("job-player").hidden = true;
    this.render();
  }

  async playBoth() {
    const a = $("jp-input-video");
    const b = $("jp-result-video");
    b.currentTime = a.currentTime;
    try {
      await Promise.all([a.play(), b.play()]);
    } catch (err) {
      this.banner(`The browser cannot play the video: ${err.message}`, "error");
    }
  }
}
