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

  const REGRESSOR_KINDS = new Set(["train_regressor", "pipeline"]);
  const SVG_NS = "http://www.w3.org/2000/svg";
  const PLOT_SIZE = 480; // px, the localize plot's width and height
  // 95 % of a 2-D Gaussian lies inside the ellipse x^T S^-1 x = k^2, k^2 the chi-square(2) quantile: -2 ln 0.05.
  const ELLIPSE_K = Math.sqrt(-2 * Math.log(0.05)); // 2.448
  const HEADING_FRACTION = 0.06; // length of the drawn viewing direction, as a fraction of the plot's span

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
    const localizeHolder = el("div", { id: "localize-holder" });
    view.replaceChildren(title, status, summary, el("h2", { text: "Stages" }), stages,
      el("h2", { text: "Pictures" }), pictures, el("h2", { text: "Rendered views" }), thumbsNote, thumbs,
      el("h2", { text: "Regressor metrics" }), metrics, localizeHolder, el("h2", { text: "Artifacts" }), files,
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
      if (REGRESSOR_KINDS.has(job.kind) && !localizeHolder.childElementCount) {
        localizeHolder.replaceChildren(el("h2", { text: "Localize images" }), localizePanel(job, owner));
      }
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

  // ---- localize: drop images, see their poses on a top-down plot ------------------------------------------------

  function svg(tag, attrs, ...children) {
    const node = document.createElementNS(SVG_NS, tag);
    for (const [name, value] of Object.entries(attrs || {})) {
      if (name === "text") node.textContent = String(value);
      else node.setAttribute(name, String(value));
    }
    node.append(...children);
    return node;
  }

  // The 95 % ellipse of the x-y block [[a, b], [b, c]] of a covariance: semi-axes along its eigenvectors,
  // k sqrt(lambda) each, the major axis at `angle` radians from +x.
  function ellipseOf(cov) {
    const a = cov[0][0];
    const b = cov[0][1];
    const c = cov[1][1];
    const mid = (a + c) / 2;
    const radius = Math.sqrt(((a - c) / 2) ** 2 + b * b);
    return {
      major: ELLIPSE_K * Math.sqrt(Math.max(mid + radius, 0)),
      minor: ELLIPSE_K * Math.sqrt(Math.max(mid - radius, 0)),
      angle: 0.5 * Math.atan2(2 * b, a - c),
    };
  }

  // Top-down plot in the scene's x-y plane (x right, y up): the scene's camera box, the job's virtual cameras,
  // and each localized image as its position, viewing direction and 95 % ellipse.
  function localizePlot(results, context) {
    const points = [];
    for (const r of results) {
      const e = ellipseOf(r.covariance);
      points.push([r.position[0] - e.major, r.position[1] - e.major], [r.position[0] + e.major, r.position[1] + e.major]);
    }
    if (context.bounds) points.push(context.bounds.min, context.bounds.max);
    for (const v of context.virtual) points.push(v);
    const xs = points.map((p) => p[0]);
    const ys = points.map((p) => p[1]);
    const span = Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys), 1e-6) * 1.1;
    const cx = (Math.max(...xs) + Math.min(...xs)) / 2;
    const cy = (Math.max(...ys) + Math.min(...ys)) / 2;
    const scale = PLOT_SIZE / span; // px per scene unit, the same on both axes
    const px = (x) => PLOT_SIZE / 2 + (x - cx) * scale;
    const py = (y) => PLOT_SIZE / 2 - (y - cy) * scale; // y up
    const plot = svg("svg", { id: "localize-plot", width: PLOT_SIZE, height: PLOT_SIZE,
      viewBox: `0 0 ${PLOT_SIZE} ${PLOT_SIZE}`, role: "img", "data-scale": scale },
    svg("title", { text: "Localized images, top-down (scene x right, y up), with 95 % ellipses" }),
    svg("rect", { x: 0, y: 0, width: PLOT_SIZE, height: PLOT_SIZE, fill: "#fff", stroke: "#d9dee3" }),
    svg("text", { x: PLOT_SIZE - 8, y: PLOT_SIZE - 8, "text-anchor": "end", "font-size": 11, fill: "#5f6b76",
      text: `x → (scene frame; ${fmtNumber(span / 5)} per fifth of the width)` }),
    svg("text", { x: 8, y: 16, "font-size": 11, fill: "#5f6b76", text: "y ↑" }));
    if (context.bounds) {
      const [x0, y0] = context.bounds.min;
      const [x1, y1] = context.bounds.max;
      plot.append(svg("rect", { class: "camera-box", x: px(x0), y: py(y1), width: Math.max((x1 - x0) * scale, 1),
        height: Math.max((y1 - y0) * scale, 1), fill: "none", stroke: "#1a9641", "stroke-dasharray": "4 3" },
      svg("title", { text: "training camera box (the scene's bounds)" })));
    }
    for (const [x, y] of context.virtual) {
      plot.append(svg("circle", { class: "virtual", cx: px(x), cy: py(y), r: 2, fill: "#d7191c", opacity: 0.6 }));
    }
    results.forEach((r, i) => {
      const e = ellipseOf(r.covariance);
      const [x, y] = r.position;
      const forward = [r.camera_to_world[0][2], r.camera_to_world[1][2]]; // the camera's z axis (viewing direction)
      const norm = Math.hypot(forward[0], forward[1]) || 1;
      const reach = HEADING_FRACTION * span;
      const tip = [x + (reach * forward[0]) / norm, y + (reach * forward[1]) / norm];
      plot.append(svg("g", { class: "localized", "data-index": i, "data-name": r.name, "data-x": x, "data-y": y,
        "data-major": e.major, "data-minor": e.minor, "data-angle": e.angle },
      svg("title", { text: `${r.name}: (${r.position.map(fmtNumber).join(", ")})` }),
      svg("ellipse", { cx: px(x), cy: py(y), rx: Math.max(e.major * scale, 0.5), ry: Math.max(e.minor * scale, 0.5),
        transform: `rotate(${(-e.angle * 180) / Math.PI} ${px(x)} ${py(y)})`, fill: "#1f6feb", "fill-opacity": 0.15,
        stroke: "#1f6feb" }),
      svg("line", { x1: px(x), y1: py(y), x2: px(tip[0]), y2: py(tip[1]), stroke: "#1d232a", "stroke-width": 2 }),
      svg("circle", { cx: px(x), cy: py(y), r: 4, fill: "#1f6feb", stroke: "#fff" }),
      svg("text", { x: px(x) + 6, y: py(y) - 6, "font-size": 11, text: String(i + 1) })));
    });
    return plot;
  }

  function localizeRows(results) {
    return results.map((r, i) => {
      const sx = Math.sqrt(r.covariance[0][0]);
      const sy = Math.sqrt(r.covariance[1][1]);
      const sr = (Math.sqrt((r.covariance[3][3] + r.covariance[4][4] + r.covariance[5][5]) / 3) * 180) / Math.PI;
      return el("tr", { "data-name": r.name },
        el("td", { text: String(i + 1) }), el("td", { class: "mono", text: r.name }),
        el("td", { class: "pose", text: r.position.map((v) => v.toFixed(3)).join(", ") }),
        el("td", { text: r.quaternion_wxyz.map((v) => v.toFixed(3)).join(", ") }),
        el("td", { text: `${sx.toFixed(3)}, ${sy.toFixed(3)}` }), el("td", { text: `${sr.toFixed(2)}°` }),
        el("td", { class: "muted", text: r.warnings.join("; ") }));
    });
  }

  // The panel of a regressor or pipeline job: drop images (or choose them) to localize them with the job's model.
  function localizePanel(job, owner) {
    const status = el("p", { class: "muted", id: "localize-status", role: "status",
      text: "Drop camera images here (PNG, JPEG, WebP, BMP) or choose them: the job's exported regressor "
        + "estimates each camera pose, drawn with its 95 % uncertainty ellipse." });
    const input = el("input", { type: "file", id: "localize-files", multiple: true,
      accept: "image/png,image/jpeg,image/webp,image/bmp" });
    const drop = el("div", { id: "localize-drop", class: "dropzone", tabindex: 0 },
      el("label", {}, "drop images here, or ", input));
    const output = el("div", { id: "localize-result" });
    const context = { bounds: null, virtual: [], loaded: false };
    let results = [];

    async function loadContext() {
      if (context.loaded) return;
      context.loaded = true;
      if (job.scene_id) {
        try { context.bounds = (await api(`/v1/scenes/${encodeURIComponent(job.scene_id)}`)).bounds; } catch (_) { /* no box */ }
      }
      if (job.kind === "pipeline") {
        try {
          const query = await artifactJson({ key: `jobs/${job.id}/poses.json` });
          context.virtual = query.frames.map((f) => [f.c2w[0][3], f.c2w[1][3]]);
        } catch (_) { /* no virtual cameras (yet) to draw */ }
      }
    }

    async function localize(files) {
      const images = [...files].filter((f) => f.size > 0);
      if (!images.length) return;
      status.className = "muted";
      status.textContent = `localizing ${images.length} image${images.length > 1 ? "s" : ""}…`;
      const form = new FormData();
      for (const f of images) form.append("images", f, f.name);
      try {
        const [answer] = await Promise.all([
          api(`/v1/regressors/${encodeURIComponent(job.id)}/localize`, { method: "POST", body: form }),
          loadContext(),
        ]);
        if (!owner.alive) return;
        results = results.concat(answer.images);
        status.textContent = `${results.length} localized by ${answer.model.key} (${answer.model.input_width}x`
          + `${answer.model.input_height} input) in ${fmtSeconds(answer.seconds)}; positions in `
          + `${answer.model.position_unit === "m" ? "metres" : "scene units"}, ellipses at 95 % (x-y block of the covariance).`;
        output.replaceChildren(localizePlot(results, context),
          table(["#", "image", "position x, y, z", "quaternion w, x, y, z", "σx, σy", "σ rotation", "warnings"],
            localizeRows(results)));
      } catch (err) {
        if (!owner.alive) return;
        status.className = "error";
        status.textContent = `could not localize: ${err.message}`;
      }
    }

    drop.addEventListener("dragover", (event) => { event.preventDefault(); drop.classList.add("over"); });
    drop.addEventListener("dragleave", () => drop.classList.remove("over"));
    drop.addEventListener("drop", (event) => {
      event.preventDefault();
      drop.classList.remove("over");
      localize(event.dataTransfer.files);
    });
    input.addEventListener("change", () => { localize(input.files); input.value = ""; });
    return el("section", { id: "localize" }, status, drop, output);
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
