// sea-serve's page: sends an image to POST /v1/affordance and draws the answer over it.
// Heatmaps are fetched as raw floats on the patch grid with β = 0 and upsampled here
// (bilinear, half-pixel centres, as the server does), so the β slider re-thresholds
// without a new request. Every request goes to this page's own origin.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  key: sessionStorage.getItem("sea-key") || "",
  model: null,
  image: null,      // the last image sent (Blob)
  bitmap: null,     // its decoded pixels, drawn on #picture
  answer: null,
  selected: 0,      // index into maps()
  inFlight: false,
  live: false,
  stream: null,
  sample: -1,       // the example image shown (index into samples), -1: another image
  samples: [],      // the model's example images: {label, url, file (once fetched)}
};

// ---- talking to the server -------------------------------------------------------------

function headers() {
  return state.key ? { Authorization: `Bearer ${state.key}` } : {};
}

/** A plain-words sentence for an API error (`{"error": {"code", "message"}}`). */
function explain(status, body, retryAfter) {
  const e = (body && body.error) || {};
  switch (e.code) {
    case "too_large": return "That image is too large for this server. Choose a smaller one.";
    case "undecodable_image":
    case "unsupported_media_type":
      return "That file is not an image this server can read (JPEG, PNG, WebP, BMP, TIFF or GIF).";
    case "overloaded": return `The server is busy. Try again in ${retryAfter || 1} s.`;
    case "not_ready": return "The model is still loading, or the server is shutting down. Try again in a moment.";
    case "unauthorized": return "This server needs an API key (enter it above).";
    case "deadline_exceeded": return "The server could not answer in time. Try again.";
    default:
      return e.message ? e.message : `The server answered ${status}.`;
  }
}

class ApiError extends Error {}

// Requests in flight now, and the most there ever were (the UI test reads it).
let pending = 0;
window.seaMaxInFlight = 0;

async function call(url, init = {}) {
  let r;
  pending++;
  window.seaMaxInFlight = Math.max(window.seaMaxInFlight, pending);
  try {
    r = await fetch(url, { ...init, headers: { ...headers(), ...(init.headers || {}) } });
  } catch (err) {
    throw new ApiError("The server cannot be reached (or it closed the connection: an image over its size limit is refused that way).");
  } finally {
    pending--;
  }
  const body = await r.json().catch(() => null);
  if (r.status === 401) showKeyForm();
  if (!r.ok) throw new ApiError(explain(r.status, body, r.headers.get("retry-after")));
  return body;
}

/** An image's bytes, as a Blob (counted in flight like every call). */
async function fetchBlob(url) {
  pending++;
  window.seaMaxInFlight = Math.max(window.seaMaxInFlight, pending);
  try {
    const r = await fetch(url, { headers: headers() });
    if (!r.ok) throw new ApiError(`The server answered ${r.status}.`);
    return await r.blob();
  } finally {
    pending--;
  }
}

async function loadModel() {
  try {
    state.model = await call("/v1/model");
  } catch (err) {
    showError(err.message);
    return;
  }
  $("key-form").hidden = true;
  const m = state.model;
  $("model-name").textContent = `${m.name} ${m.version} — input ${m.preprocess.width}×${m.preprocess.height}, ${m.device}`;
  $("model-description").textContent = m.description;
  $("model-vocab").textContent =
    `${m.actions.length} actions, ${m.objects.length} objects, ${m.pairs.length} valid pairs` +
    (m.text_queries ? "; free-text queries available" : "; no text encoder: free text is not available");
  fill($("action"), m.actions, "any action");
  fill($("object"), m.objects, "any object");
  $("text").disabled = !m.text_queries;
  $("beta").value = m.heatmap.beta;
  showBeta();
  $("ask").disabled = !state.image;
  loadSamples(m);
}

/** The bundle's example images as buttons beside "choose a file": the list, then each
 *  picture in turn (a button is enabled once its picture is here). A server or bundle
 *  without samples shows none. */
async function loadSamples(m) {
  const box = $("samples-box"), list = $("samples");
  state.samples.forEach((s) => s.src && URL.revokeObjectURL(s.src));
  state.samples = [];
  list.replaceChildren();
  box.hidden = true;
  let listing;
  try {
    listing = await call(`/v1/models/${encodeURIComponent(m.name)}/versions/${encodeURIComponent(m.version)}/samples`);
  } catch {
    return;
  }
  state.samples = listing.samples.map((s, i) => {
    const b = document.createElement("button");
    b.type = "button";
    b.disabled = true;
    b.title = `Run the model on this example: ${s.label}`;
    b.setAttribute("aria-pressed", "false");
    const img = document.createElement("img");
    img.alt = "";
    img.width = s.width;
    img.height = s.height;
    const label = document.createElement("span");
    label.className = "sample-label";
    label.textContent = s.label;
    b.append(img, label);
    b.addEventListener("click", () => {
      const f = state.samples[i].file;
      if (!f) return;
      // On a narrow screen the picture is above the examples: bring it into view.
      const r = $("stage").getBoundingClientRect();
      if (r.bottom < 0 || r.top > window.innerHeight) $("stage").scrollIntoView({ block: "start" });
      send(f, i);
    });
    const li = document.createElement("li");
    li.append(b);
    list.append(li);
    return { ...s, button: b, img };
  });
  box.hidden = state.samples.length === 0;
  for (const [i, s] of state.samples.entries()) {
    try {
      const blob = await fetchBlob(s.url);
      s.file = new File([blob], `sample-${i}${s.url.endsWith(".png") ? ".png" : ".jpg"}`, { type: blob.type || s.content_type });
      s.src = URL.createObjectURL(blob);
      s.img.src = s.src;
      s.button.disabled = false;
    } catch {
      s.button.title = "This example could not be loaded.";
    }
  }
}

function markSample(i) {
  state.sample = i;
  state.samples.forEach((s, k) => s.button.setAttribute("aria-pressed", String(k === i)));
}

function fill(select, labels, any) {
  select.replaceChildren(new Option(any, ""), ...labels.map((l) => new Option(l.phrase, l.label)));
}

async function pollReady() {
  const el = $("ready");
  try {
    const r = await fetch("/readyz");
    el.textContent = r.ok ? "server ready" : "server not ready";
    el.className = r.ok ? "ready ok" : "ready bad";
  } catch {
    el.textContent = "server unreachable";
    el.className = "ready bad";
  }
}

/** Sends `blob` (the example image `sample`, or -1) with the intent form's options; never
 *  more than one request in flight. */
async function send(blob, sample = -1) {
  if (state.inFlight) return;
  state.inFlight = true;
  state.image = blob;
  markSample(sample);
  $("ask").disabled = false;
  const q = new URLSearchParams({
    top_k: "5", heatmap: "raw", heatmaps: "all", heatmap_size: "grid", threshold: "0",
  });
  for (const k of ["action", "object", "text", "ranking"]) {
    const v = $(k).value.trim();
    if (v && !(k === "ranking" && v === "joint")) q.set(k, v);
  }
  const form = new FormData();
  form.append("image", blob, blob.name || "image");
  try {
    const [answer, bitmap] = await Promise.all([
      call(`/v1/affordance?${q}`, { method: "POST", body: form }),
      createImageBitmap(blob).catch(() => null),
    ]);
    hideError();
    state.answer = answer;
    state.bitmap = bitmap;
    state.selected = 0;
    render();
  } catch (err) {
    showError(err.message);
  } finally {
    state.inFlight = false;
  }
}

// ---- heatmaps --------------------------------------------------------------------------

function floats(b64) {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  return new Float32Array(bytes.buffer);
}

/** Bilinear upsampling with half-pixel centres (PyTorch align_corners=False). */
function upsample(grid, gw, gh, w, h) {
  const out = new Float32Array(w * h);
  const sx = gw / w, sy = gh / h;
  for (let y = 0; y < h; y++) {
    const fy = Math.max((y + 0.5) * sy - 0.5, 0);
    const y0 = Math.min(Math.floor(fy), gh - 1), y1 = Math.min(y0 + 1, gh - 1), wy = fy - y0;
    for (let x = 0; x < w; x++) {
      const fx = Math.max((x + 0.5) * sx - 0.5, 0);
      const x0 = Math.min(Math.floor(fx), gw - 1), x1 = Math.min(x0 + 1, gw - 1), wx = fx - x0;
      const top = grid[y0 * gw + x0] * (1 - wx) + grid[y0 * gw + x1] * wx;
      const bottom = grid[y1 * gw + x0] * (1 - wx) + grid[y1 * gw + x1] * wx;
      out[y * w + x] = top * (1 - wy) + bottom * wy;
    }
  }
  return out;
}

// A perceptual colour map (viridis-like stops), value in (0, 1].
const STOPS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
function colour(v) {
  const t = Math.min(Math.max(v, 0), 1) * (STOPS.length - 1);
  const i = Math.min(Math.floor(t), STOPS.length - 2), f = t - i;
  return STOPS[i].map((c, k) => Math.round(c + (STOPS[i + 1][k] - c) * f));
}

/** Every map of the answer: the text query's first (when asked), then each caption's. */
function maps() {
  const a = state.answer;
  if (!a) return [];
  const list = [];
  if (a.query && a.query.heatmap) list.push({ label: `“${a.query.text}”`, heatmap: a.query.heatmap });
  a.predictions.forEach((p) => list.push({ label: p.caption, heatmap: p.heatmap, prediction: p }));
  return list;
}

function drawPicture(w, h) {
  const c = $("picture");
  c.width = w; c.height = h;
  const ctx = c.getContext("2d");
  if (state.bitmap) ctx.drawImage(state.bitmap, 0, 0, w, h);
  else { ctx.fillStyle = "#444"; ctx.fillRect(0, 0, w, h); }
}

/** Draws the selected map at β over the image: colour where the map is above β, nothing
 *  elsewhere, the peak as a ring and the region's bounding box. */
function drawOverlay() {
  const a = state.answer, entry = maps()[state.selected];
  const c = $("overlay");
  const w = a.image.width, h = a.image.height;
  c.width = w; c.height = h;
  const ctx = c.getContext("2d");
  ctx.clearRect(0, 0, w, h);
  if (!entry || !entry.heatmap) { $("selected").textContent = "No heatmap for this entry."; return; }
  const beta = Number($("beta").value);
  const hm = entry.heatmap;
  const values = upsample(floats(hm.data), hm.width, hm.height, w, h);
  const img = ctx.createImageData(w, h);
  let peak = 0, on = 0, x0 = w, y0 = h, x1 = -1, y1 = -1;
  for (let i = 0; i < values.length; i++) {
    const v = values[i];
    if (v > values[peak]) peak = i;
    if (v < beta || v <= 0) continue;
    const [r, g, b] = colour(v);
    const d = img.data, o = 4 * i;
    d[o] = r; d[o + 1] = g; d[o + 2] = b; d[o + 3] = Math.round(255 * (0.35 + 0.5 * v));
    on++;
    const x = i % w, y = (i - x) / w;
    x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
  }
  ctx.putImageData(img, 0, 0);
  const line = Math.max(2, Math.round(Math.max(w, h) / 200));
  ctx.lineWidth = line;
  if (x1 >= 0) { ctx.strokeStyle = "#ffffff"; ctx.strokeRect(x0, y0, x1 - x0 + 1, y1 - y0 + 1); }
  const px = peak % w, py = (peak - px) / w;
  ctx.strokeStyle = "#ff2d55";
  ctx.beginPath(); ctx.arc(px, py, 4 * line, 0, 2 * Math.PI); ctx.stroke();
  c.dataset.coverage = (on / values.length).toFixed(4);
  $("selected").textContent =
    `${entry.label}: peak at (${px}, ${py}), ${(100 * on / values.length).toFixed(1)} % of the image above β = ${beta.toFixed(2)}.`;
}

// ---- the answer ------------------------------------------------------------------------

function render() {
  const a = state.answer;
  $("placeholder").hidden = true;
  drawPicture(a.image.width, a.image.height);
  drawOverlay();
  const list = $("captions");
  list.replaceChildren(...maps().map((entry, i) => {
    const li = document.createElement("li");
    const b = document.createElement("button");
    b.type = "button";
    b.setAttribute("aria-pressed", String(i === state.selected));
    const text = document.createElement("span");
    text.className = "caption-text";
    text.textContent = entry.label + (entry.prediction && !entry.prediction.known_pair ? " (a pair the model does not list)" : "");
    b.append(text);
    if (entry.prediction) {
      const score = document.createElement("span");
      score.className = "score";
      const bar = document.createElement("span");
      bar.className = "bar";
      const fill = document.createElement("span");
      fill.style.width = `${(100 * entry.prediction.score).toFixed(1)}%`;
      bar.append(fill);
      score.append(bar, `${(100 * entry.prediction.score).toFixed(1)} %`);
      b.append(score);
    }
    b.addEventListener("click", () => select(i));
    li.append(b);
    return li;
  }));
  const q = a.query;
  $("query").hidden = !q;
  if (q) {
    $("nearest").replaceChildren(...q.nearest.map((n) => {
      const li = document.createElement("li");
      li.textContent = `${n.caption} — similarity ${n.similarity.toFixed(3)}`;
      return li;
    }));
  }
  const t = a.timing_ms;
  $("timing").textContent =
    `queue ${t.queue.toFixed(1)} ms · preprocess ${t.preprocess.toFixed(1)} ms · inference ` +
    `${t.inference.toFixed(1)} ms · postprocess ${t.postprocess.toFixed(1)} ms · batch of ${a.batch_size}`;
}

function select(i) {
  state.selected = i;
  document.querySelectorAll("#captions button").forEach((b, k) => b.setAttribute("aria-pressed", String(k === i)));
  drawOverlay();
}

function showBeta() { $("beta-value").textContent = Number($("beta").value).toFixed(2); }

function showError(text) { const e = $("error"); e.textContent = text; e.hidden = false; }
function hideError() { $("error").hidden = true; }

function showKeyForm() { $("key-form").hidden = false; $("key-input").focus(); }

// ---- camera ----------------------------------------------------------------------------

async function startCamera() {
  try {
    state.stream = await navigator.mediaDevices.getUserMedia({ video: true });
  } catch (err) {
    showError(`The camera is not available: ${err.message}`);
    return;
  }
  const v = $("video");
  v.srcObject = state.stream;
  v.hidden = false;
  $("placeholder").hidden = true;
  $("camera-capture").disabled = false;
  $("camera-live").disabled = false;
}

function frame() {
  const v = $("video");
  const c = document.createElement("canvas");
  c.width = v.videoWidth; c.height = v.videoHeight;
  c.getContext("2d").drawImage(v, 0, 0);
  return new Promise((resolve) => c.toBlob(resolve, "image/jpeg", 0.9));
}

/** Live mode: the next frame leaves when the last answer is back. */
async function liveLoop() {
  while (state.live) {
    const blob = await frame();
    if (blob) await send(blob);
    await new Promise((r) => setTimeout(r, 0));
  }
}

// ---- wiring ----------------------------------------------------------------------------

$("file").addEventListener("change", (e) => { const f = e.target.files[0]; if (f) send(f); });
const stage = $("stage");
stage.addEventListener("dragover", (e) => { e.preventDefault(); stage.classList.add("dragging"); });
stage.addEventListener("dragleave", () => stage.classList.remove("dragging"));
stage.addEventListener("drop", (e) => {
  e.preventDefault();
  stage.classList.remove("dragging");
  const f = e.dataTransfer.files[0];
  if (f) send(f);
});
document.addEventListener("paste", (e) => {
  const item = [...e.clipboardData.items].find((i) => i.kind === "file");
  if (item) send(item.getAsFile());
});
$("intent").addEventListener("submit", (e) => { e.preventDefault(); if (state.image) send(state.image, state.sample); });
$("beta").addEventListener("input", () => { showBeta(); if (state.answer) drawOverlay(); });
$("camera-start").addEventListener("click", startCamera);
$("camera-capture").addEventListener("click", async () => { const b = await frame(); if (b) send(b); });
$("camera-live").addEventListener("change", (e) => { state.live = e.target.checked; if (state.live) liveLoop(); });
$("key").addEventListener("submit", (e) => {
  e.preventDefault();
  state.key = $("key-input").value.trim();
  sessionStorage.setItem("sea-key", state.key);
  hideError();
  loadModel();
});

loadModel();
pollReady();
setInterval(pollReady, 5000);
