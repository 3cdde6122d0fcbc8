// LENS farm dashboard: a small page over the JSON API (see services/api/routes/dashboard.py).
// The API key lives in this tab's sessionStorage and goes out as `Authorization: Bearer` to this origin only.
// Every value from the API is put in the page as text (textContent), never as HTML.
"use strict";

(() => {
  const KEY_STORAGE = "lens.apiKey";
  const POLL_MS = 1000;
  const SCENE_POLL_MS = 5000;
  const ARTIFACT_EVERY = 3; // job polls between artifact refreshes while a job runs
  const THUMBNAILS = 24;
  const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
  const PICTURES = [
    ["plots/top_down.png", "pose-plot",
      "Pose plot: training (green), test (blue) and virtual (red) cameras on the density points at camera height"],
    ["plots/contact_sheet.png", "contact-sheet", "Contact sheet of the rendered views"],
    ["plots/error_cdf.png", "error-cdf", "CoordiNet test errors: cumulative distribution"],
    ["plots/error_vs_ratio.png", "error-vs-ratio", "Median test error versus synthetic ratio"],
    ["plots/density_slice.png", "density-slice", "Density volume: the densest slice at camera height"],
  ];
  const METRICS = [
    ["median_translation_m", "median translation error", (v) => `${fmtNumber(v)} m`],
    ["median_rotation_deg", "median rotation error", (v) => `${fmtNumber(v)}°`],
    ["frames", "evaluated frames", String],
    ["split", "evaluated split", String],
    ["real_frames", "real training frames", String],
    ["synthetic_frames", "synthetic training frames", String],
    ["backbone", "backbone", String],
    ["image_size", "input size", (v) => v.join(" x ")],
    ["epochs", "epochs", String],
    ["train_seconds", "training time", (v) => fmtSeconds(v)],
  ];

  let page = null; // what the current view started: timers to stop and blob URLs to free

  // ---- small helpers -----------------------------------------------------------------------------------------

  function el(tag, props, ...children) {
    const node = document.createElement(tag);
    for (const [name, value] of Object.entries(props || {})) {
      if (value === null || value === undefined || value === false) continue;
      if (name === "text") node.textContent = String(value);
      else if (name === "class") node.className = value;
      else if (name === "onclick") node.addEventListener("click", value);
      else node.setAttribute(name, value === true ? "" : String(value));
    }
    for (const child of children.flat()) {
      if (child === null || child === undefined) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  const fmtNumber = (v) => (typeof v === "number" ? (Math.abs(v) >= 100 ? v.toFixed(1) : v.toPrecision(3)) : "-");

  function fmtSeconds(s) {
    if (s === null || s === undefined) return "-";
    if (s < 60) return `${s.toFixed(1)} s`;
    const m = Math.floor(s / 60);
    return m < 60 ? `${m} min ${Math.round(s % 60)} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
  }

  function fmtTime(iso) {
    if (!iso) return "-";
    const d = new Date(iso);
    return Number.isNaN(d.getTime()) ? iso : d.toLocaleString();
  }

  function fmtBytes(n) {
    const units = ["B", "KiB", "MiB", "GiB"];
    let v = n;
    let i = 0;
    while (v >= 1024 && i < units.length - 1) { v /= 1024; i += 1; }
    return i === 0 ? `${v} B` : `${v.toFixed(1)} ${units[i]}`;
  }

  function percentOf(item) {
    if (item.state === "succeeded") return 100;
    const f = item.progress && item.progress.fraction;
    return typeof f === "number" ? Math.round(100 * f) : null;
  }

  function progressCell(item) {
    const pct = percentOf(item);
    const bar = el("progress", { max: 100 });
    if (pct !== null) bar.value = pct;
    const done = item.progress ? `${item.progress.done}/${item.progress.total}` : "";
    return el("div", { class: "progress", title: done },
      bar, el("span", { class: "pct", text: pct === null ? "…" : `${pct}%` }));
  }

  const badge = (state) => el("span", { class: `state state-${state}`, text: state });
  const jobLink = (id) => el("a", { href: `#/jobs/${encodeURIComponent(id)}`, class: "mono", title: id, text: id.slice(0, 8) });
  const sceneLink = (id) => (id ? el("a", { href: `#/scenes/${encodeURIComponent(id)}`, class: "mono", title: id, text: id.slice(0, 8) }) : "-");

  function table(header, rows) {
    return el("table", {},
      el("thead", {}, el("tr", {}, header.map((h) => el("th", { text: h })))),
      el("tbody", {}, rows));
  }

  function facts(pairs) {
    return el("dl", { class: "facts" }, pairs.filter((p) => p).flatMap(([k, v]) => [el("dt", { text: k }), el("dd", {}, v)]));
  }

  // ---- the API ----------------------------------------------------------------------------------------------

  class ApiFailure extends Error {
    constructor(status, message) { super(message); this.status = status; }
  }

  const apiKey = () => sessionStorage.getItem(KEY_STORAGE);

  async function authorizedFetch(url, options = {}) {
    const key = apiKey();
    if (!key) throw new ApiFailure(401, "no API key");
    const headers = { ...(options.headers || {}), Authorization: `Bearer ${key}` };
    const response = await fetch(url, { ...options, headers, credentials: "omit", cache: "no-store" });
    if (response.status === 401) {
      signOut("The API refused the key (unknown or revoked); paste a valid one.");
      throw new ApiFailure(401, "unauthorized");
    }
    if (!response.ok) {
      let message = `${response.status} ${response.statusText}`;
      try {
        const body = await response.json();
        if (body && body.error) message = `${response.status} ${body.error.code}: ${body.error.message}`;
      } catch (_) { /* not JSON: keep the status line */ }
      throw new ApiFailure(response.status, message);
    }
    return response;
  }

  const api = async (path, options) => (await authorizedFetch(path, options)).json();

  // The API's streaming route of an artifact, relative to this page (the page's origin is the API's).
  const streamPath = (artifact) => `/v1/artifacts/${artifact.key.split("/").map(encodeURIComponent).join("/")}`;

  // An artifact as something an <img> or a link can use: presigned URLs as they are, the API's streaming
  // route fetched with the key into a blob URL (freed when the view changes).
  async function artifactUrl(artifact, owner) {
    if (artifact.url_expires_at) return artifact.url;
    const blob = await (await authorizedFetch(streamPath(artifact))).blob();
    const url = URL.createObjectURL(blob);
    owner.urls.push(url);
    return url;
  }

  // JSON artifacts always come through the API's own streaming route (a presigned URL on another origin
  // would need CORS on the bucket).
  async function artifactJson(artifact) {
    return (await authorizedFetch(streamPath(artifact))).json();
  }

  // ---- pages ------------------------------------------------------------------------------------------------

  function newPage() {
    if (page) {
      page.alive = false;
      page.timers.forEach(clearTimeout);
      page.urls.forEach((u) => URL.revokeObjectURL(u));
    }
    if (page) page.aborts.forEach((controller) => controller.abort());
    page = { alive: true, timers: [], urls: [], aborts: [] };
    return page;
  }

  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

  // Follow a job's server-sent events (GET /v1/jobs/{id}/events). fetch, not EventSource: EventSource cannot send
  // the API key. `onEvent(event)` sees every event; a dropped stream resumes with Last-Event-ID. Resolves true when
  // the job's terminal event came (or the page was left), false when the stream is unavailable (an older server,
  // a proxy that strips it, a stream that keeps breaking): the caller polls instead.
  async function followEvents(owner, jobId, onEvent) {
    let lastId = null;
    let failures = 0;
    while (owner.alive && failures < 3) {
      const controller = new AbortController();
      owner.aborts.push(controller);
      const headers = { Accept: "text/event-stream", ...(lastId ? { "Last-Event-ID": lastId } : {}) };
      let response;
      try {
        response = await authorizedFetch(`/v1/jobs/${encodeURIComponent(jobId)}/events`,
          { headers, signal: controller.signal });
      } catch (err) {
        if (!owner.alive || (err instanceof ApiFailure && err.status === 401)) return true;
        if (err instanceof ApiFailure && [404, 405, 406, 501].includes(err.status)) return false;
        failures += 1;
        await sleep(1000 * failures);
        continue;
      }
      if (!(response.headers.get("content-type") || "").startsWith("text/event-stream")) return false;
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      let data = [];
      let id = null;
      try {
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buffer += value;
          let newline;
          while ((newline = buffer.indexOf("\n")) >= 0) {
            const line = buffer.slice(0, newline).replace(/\r$/, "");
            buffer = buffer.slice(newline + 1);
            if (line === "") {
              if (data.length) {
                const event = JSON.parse(data.join("\n"));
                lastId = id ?? event.id;
                failures = 0;
                onEvent(event);
                if (event.type === "state" && TERMINAL.has(event.state)) return true;
              }
              data = [];
              continue;
            }
            if (line.startsWith(":")) continue;
            const colon = line.indexOf(":");
            const field = colon < 0 ? line : line.slice(0, colon);
            const text = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
            if (field === "data") data.push(text);
            else if (field === "id") id = text;
          }
        }
      } catch (_) { /* the stream broke: resume after lastId */ }
      if (!owner.alive) return true;
      failures += 1;
      await sleep(1000 * failures);
    }
    return !owner.alive;
  }

  // `step` at most once at a time: calls while it runs make one more run afterwards (events come faster than
  // a page refresh).
  function coalesced(step) {
    let running = null;
    let again = false;
    const run = async () => {
      if (running) { again = true; return running; }
      running = (async () => {
        do { again = false; await step(); } while (again);
      })();
      try { await running; } finally { running = null; }
    };
    return run;
  }

  // Run `step` now and then every `ms` while the page is shown; errors show in `status` and polling goes on.
  function poll(owner, ms, step, status) {
    const tick = async () => {
      if (!owner.alive) return;
      let again = true;
      try {
        again = (await step()) !== false;
        if (status) status.textContent = "";
      } catch (err) {
        if (err instanceof ApiFailure && err.status === 401) return;
        if (status) status.textContent = `could not refresh: ${err.message}`;
      }
      if (owner.alive && again) owner.timers.push(setTimeout(tick, ms));
    };
    tick();
  }

  function jobRows(items) {
    return items.map((job) => el("tr", { "data-job-id": job.id, "data-state": job.state },
      el("td", {}, jobLink(job.id)),
      el("td", { text: job.kind }),
      el("td", {}, badge(job.state)),
      el("td", { text: job.stage || "-" }),
      el("td", {}, progressCell(job)),
      el("td", { text: fmtTime(job.timings.created_at) }),
      el("td", { text: fmtSeconds(job.timings.running_s) })));
  }

  function jobsTable(listing, empty) {
    if (!listing.items.length) return el("p", { class: "muted", text: empty });
    return el("div", {},
      table(["job", "kind", "state", "stage", "progress", "created", "running"], jobRows(listing.items)),
      el("p", { class: "muted", text: `${listing.items.length} of ${listing.total} jobs, newest first` }));
  }

  function renderHome(view) {
    const owner = newPage();
    const jobs = el("div", { id: "jobs" }, el("p", { class: "muted", text: "loading…" }));
    const scenes = el("div", { id: "scenes" });
    const status = el("p", { class: "error", role: "status" });
    view.replaceChildren(el("h1", { text: "Jobs" }), status, jobs, el("h2", { text: "Scenes" }), scenes);
    poll(owner, POLL_MS, async () => {
      jobs.replaceChildren(jobsTable(await api("/v1/jobs?limit=50"), "No jobs yet: submit one with `lens farm submit`."));
    }, status);
    poll(owner, SCENE_POLL_MS, async () => {
      const listing = await api("/v1/scenes?limit=50");
      if (!listing.items.length) {
        scenes.replaceChildren(el("p", { class: "muted", text: "No scenes yet: `lens farm submit scene ARCHIVE`." }));
        return;
      }
      scenes.replaceChildren(table(["scene", "name", "format", "validation", "frames", "created"],
        listing.items.map((s) => el("tr", { "data-scene-id": s.id },
          el("td", {}, sceneLink(s.id)), el("td", { text: s.name }), el("td", { text: s.format }),
          el("td", {}, badge(s.validation.status)), el("td", { text: s.frames ?? "-" }),
          el("td", { text: fmtTime(s.created_at) })))));
    }, status);
  }

  function stageRows(job) {
    return job.stages.map((s) => {
      const took = s.started_at && s.finished_at ? (new Date(s.finished_at) - new Date(s.started_at)) / 1000 : null;
      return el("tr", { "data-stage": s.name },
        el("td", { text: s.name }), el("td", {}, badge(s.state)), el("td", {}, progressCell(s)),
        el("td", { text: fmtTime(s.started_at) }), el("td", { text: fmtTime(s.finished_at) }),
        el("td", { text: fmtSeconds(took) }), el("td", { class: "error", text: s.error || "" }));
    });
  }

  function jobFacts(job, owner, onCancel) {
    const t = job.timings;
    const cancel = TERMINAL.has(job.state) ? null
      : el("button", { type: "button", id: "cancel", onclick: onCancel, text: "cancel job" });
    return facts([
      ["state", el("span", {}, badge(job.state), " ", cancel)],
      ["stage", job.stage || "-"],
      ["progress", progressCell(job)],
      ["scene", sceneLink(job.scene_id)],
      ["priority", String(job.priority)],
      ["attempts", String(job.attempts)],
      ["created", fmtTime(t.created_at)],
      ["started", fmtTime(t.started_at)],
      ["finished", fmtTime(t.finished_at)],
      ["queued for", fmtSeconds(t.queued_s)],
      ["running for", fmtSeconds(t.running_s)],
      job.depends_on.length ? ["needs", el("span", {}, job.depends_on.map((d) => [jobLink(d), " "]))] : null,
      job.error ? ["error", el("span", { class: "error", text: `${job.error.reason}: ${job.error.message}` })] : null,
    ]);
  }

  async function downloadArtifact(artifact, owner) {
    const link = el("a", { href: await artifactUrl(artifact, owner), download: artifact.name.split("/").pop() });
    document.body.append(link);
    link.click();
    link.remove();
  }

  function renderJob(view, jobId) {
    const owner = newPage();
    const images = new Map(); // artifact key -> "size/modified" shown
    const title = el("h1", { text: `Job ${jobId}` });
    const status = el("p", { class: "error", role: "status" });
    const summary = el("div", { id: "summary" });
    const stages = el("div", { id: "stages" });
    const pictures = el("div", { id: "pictures", class: "pictures" });
    const thumbs = el("div", { id: "thumbnails", class: "thumbs" });
    const thumbsNote = el("p", { class: "muted" });
    const metrics = el("div", { id: "metrics" }, el("p", { class: "muted", text: "no regressor metrics (yet)" }));
    const files = el("details", { id: "artifacts" });
    const request = el("pre", { id: "request" });
    view.replaceChildren(title, status, summary, el("h2", { text: "Stages" }), stages,
      el("h2", { text: "Pictures" }), pictures, el("h2", { text: "Rendered views" }), thumbsNote, thumbs,
      el("h2", { text: "Regressor metrics" }), metrics, el("h2", { text: "Artifacts" }), files,
      el("details", {}, el("summary", { text: "request body" }), request));

    let lastState = null;
    let ticks = 0;
    let viewCount = null;

    const onCancel = async () => {
      try { await api(`/v1/jobs/${encodeURIComponent(jobId)}/cancel`, { method: "POST" }); } catch (err) {
        status.textContent = `cancel failed: ${err.message}`;
      }
    };

    async function showImage(holder, artifact, alt) {
      const stamp = `${artifact.size}/${artifact.modified}`;
      if (images.get(artifact.key) === stamp) return;
      images.set(artifact.key, stamp);
      const img = holder.querySelector("img") || holder.insertBefore(el("img", { alt }), holder.firstChild);
      img.src = await artifactUrl(artifact, owner);
    }

    async function refreshArtifacts() {
      const base = `/v1/jobs/${encodeURIComponent(jobId)}/artifacts`;
      const first = await api(`${base}?limit=200`);
      const afterViews = encodeURIComponent(`jobs/${jobId}/views/`);
      const views = (await api(`${base}?limit=${THUMBNAILS}&after=${afterViews}`)).items.filter((a) => a.kind === "view");
      const byName = new Map(first.items.map((a) => [a.name, a]));
      const known = new Set(PICTURES.map(([name]) => name));
      const plots = [
        ...PICTURES.filter(([name]) => byName.has(name)),
        ...first.items.filter((a) => a.kind === "plot" && a.name.endsWith(".png") && !known.has(a.name))
          .map((a) => [a.name, a.name.replace(/[^a-z0-9]+/gi, "-"), a.name]),
      ];
      if (!plots.length && !pictures.childElementCount) {
        pictures.replaceChildren(el("p", { class: "muted", text: "no pictures (yet)" }));
      }
      for (const [name, id, caption] of plots) {
        let figure = pictures.querySelector(`#${CSS.escape(id)}`);
        if (!figure) {
          pictures.querySelector("p.muted")?.remove();
          figure = el("figure", { id }, el("figcaption", { text: caption }));
          pictures.append(figure);
        }
        await showImage(figure, byName.get(name), caption);
      }
      for (const artifact of views) {
        let holder = thumbs.querySelector(`[data-key="${CSS.escape(artifact.key)}"]`);
        if (!holder) {
          holder = el("span", { "data-key": artifact.key, title: artifact.name });
          thumbs.append(holder);
        }
        await showImage(holder, artifact, artifact.name);
      }
      const shown = thumbs.childElementCount;
      thumbsNote.textContent = shown
        ? `the first ${shown} of ${viewCount ?? shown} rendered views`
        : "no rendered views (yet)";
      const metricsFile = byName.get("metrics.json");
      if (metricsFile) {
        const m = await artifactJson(metricsFile);
        metrics.replaceChildren(facts(METRICS.filter(([k]) => m[k] !== null && m[k] !== undefined)
          .map(([k, label, f]) => [label, el("span", { "data-metric": k, text: f(m[k]) })])));
      }
      const more = first.next_after ? "; more than fit here: see `lens farm artifacts`" : "";
      files.replaceChildren(
        el("summary", { text: `${first.items.length} artifacts, ${fmtBytes(first.items.reduce((n, a) => n + a.size, 0))}${more}` }),
        table(["name", "kind", "size", ""], first.items.map((a) => el("tr", {},
          el("td", { class: "mono", text: a.name }), el("td", { text: a.kind }), el("td", { text: fmtBytes(a.size) }),
          el("td", {}, el("button", { type: "button", onclick: () => downloadArtifact(a, owner), text: "download" }))))));
    }

    const refresh = async () => {
      const job = await api(`/v1/jobs/${encodeURIComponent(jobId)}`);
      title.textContent = `${job.kind} job ${job.id}`;
      summary.replaceChildren(jobFacts(job, owner, onCancel));
      stages.replaceChildren(table(["stage", "state", "progress", "started", "finished", "took", "error"],
        stageRows(job)));
      request.textContent = JSON.stringify(job.request, null, 2);
      const render = job.stages.find((s) => s.name === "render");
      viewCount = render && render.progress.total ? render.progress.total : viewCount;
      const changed = job.state !== lastState;
      lastState = job.state;
      if (changed || (!TERMINAL.has(job.state) && ticks % ARTIFACT_EVERY === 0)) await refreshArtifacts();
      ticks += 1;
      return !TERMINAL.has(job.state);
    };

    // Pushed: every event of the job's stream refreshes the page (one refresh at a time); polled every POLL_MS
    // where the stream is unavailable. `data-live` on the summary says which (events | polling | done).
    (async () => {
      let running = true;
      try { running = await refresh(); } catch (err) { status.textContent = `could not refresh: ${err.message}`; }
      if (!running || !owner.alive) { summary.dataset.live = "done"; return; }
      summary.dataset.live = "events";
      const update = coalesced(async () => {
        try { await refresh(); status.textContent = ""; } catch (err) {
          status.textContent = `could not refresh: ${err.message}`;
        }
      });
      if (await followEvents(owner, jobId, update)) {
        await update();
        summary.dataset.live = "done";
        return;
      }
      if (!owner.alive) return;
      summary.dataset.live = "polling";
      poll(owner, POLL_MS, refresh, status);
    })();
  }

  function renderScene(view, sceneId) {
    const owner = newPage();
    const status = el("p", { class: "error", role: "status" });
    const details = el("div", { id: "scene" });
    const jobs = el("div", { id: "scene-jobs" });
    view.replaceChildren(el("h1", { text: `Scene ${sceneId}` }), status, details,
      el("h2", { text: "Jobs on this scene" }), jobs);
    poll(owner, POLL_MS, async () => {
      const s = await api(`/v1/scenes/${encodeURIComponent(sceneId)}`);
      const v = s.validation;
      const splits = Object.entries(s.split_sizes || {}).map(([k, n]) => `${k} ${n}`).join(", ");
      details.replaceChildren(facts([
        ["name", s.name],
        ["format", `${s.format} (root ${s.root || "."})`],
        ["validation", el("span", {}, badge(v.status), v.error ? el("span", { class: "error", text: ` ${v.error}` }) : null)],
        ["validated", fmtTime(v.validated_at)],
        ["validation job", v.job_id ? jobLink(v.job_id) : "-"],
        ["frames", s.frames ?? "-"],
        ["splits", splits || "-"],
        ["camera bounds", s.bounds ? `${s.bounds.min.map(fmtNumber).join(", ")} .. ${s.bounds.max.map(fmtNumber).join(", ")}` : "-"],
        ["metres per unit", s.metric_scale ?? "unknown"],
        ["archive", `${s.archive.kind}, ${fmtBytes(s.archive.bytes)}, ${s.archive.members} members`],
        ["source", s.source_uri || "upload"],
        ["created", fmtTime(s.created_at)],
      ]));
      jobs.replaceChildren(jobsTable(await api(`/v1/jobs?limit=50&scene_id=${encodeURIComponent(sceneId)}`),
        "No jobs on this scene yet."));
    }, status);
  }

  // ---- sign-in and routing ----------------------------------------------------------------------------------

  function signOut(message) {
    sessionStorage.removeItem(KEY_STORAGE);
    newPage();
    showLogin(message || "");
  }

  function showLogin(message) {
    document.getElementById("view").replaceChildren();
    document.getElementById("login").hidden = false;
    document.getElementById("sign-out").hidden = true;
    document.getElementById("who").textContent = "";
    document.getElementById("login-error").textContent = message;
    document.getElementById("api-key").focus();
  }

  function route() {
    const key = apiKey();
    if (!key) { showLogin(""); return; }
    document.getElementById("login").hidden = true;
    document.getElementById("sign-out").hidden = false;
    document.getElementById("who").textContent = `key ${key.slice(0, 12)}…`;
    const view = document.getElementById("view");
    const [, kind, id] = (location.hash.replace(/^#\/?/, "").match(/^(jobs|scenes)\/([^/]+)$/) || []);
    if (kind === "jobs") renderJob(view, decodeURIComponent(id));
    else if (kind === "scenes") renderScene(view, decodeURIComponent(id));
    else renderHome(view);
  }

  async function signIn(event) {
    event.preventDefault();
    const key = document.getElementById("api-key").value.trim();
    if (!key) return;
    const response = await fetch("/v1/jobs?limit=1", { headers: { Authorization: `Bearer ${key}` }, credentials: "omit" });
    if (response.status === 401) {
      document.getElementById("login-error").textContent = "The API refused this key (unknown or revoked).";
      return;
    }
    sessionStorage.setItem(KEY_STORAGE, key);
    document.getElementById("api-key").value = "";
    route();
  }

  document.addEventListener("DOMContentLoaded", () => {
    document.getElementById("login").addEventListener("submit", signIn);
    document.getElementById("sign-out").addEventListener("click", () => signOut(""));
    window.addEventListener("hashchange", route);
    route();
  });
})();
