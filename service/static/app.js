// The try-it page: submit a mesh and a video to POST /animate, follow GET /jobs/{id}, show the
// result. Errors are the API's problem+json documents (RFC 9457), shown in plain words.
const $ = (id) => document.getElementById(id);
const TERMINAL = new Set(['succeeded', 'failed', 'canceled']);
const POLL_MS = 500;
const STAGES = {
  queued: 'waiting in the queue',
  load_mesh: 'reading the mesh',
  decode_video: 'decoding the video',
  segment: 'finding the subject in the video',
  frame: 'framing the silhouettes',
  model: 'running the model',
  export: 'writing the animated GLB',
  preview: 'rendering the preview',
  report: 'writing the report',
  done: 'done',
};

const state = { job: null, viewer: null, timer: null, urls: [] };
// For the console and the browser tests: the current job and viewer.
window.rdmesh = state;

class ApiError extends Error {
  constructor(problem) {
    super(problem.detail || problem.title);
    this.problem = problem;
  }
}

// ------------------------------------------------------------------ talking to the API
function apiBase() {
  return ($('api-url').value.trim() || window.location.origin).replace(/\/+$/, '');
}

function withKey(headers = {}) {
  const key = $('api-key').value.trim();
  return key ? { ...headers, 'X-API-Key': key } : headers;
}

async function api(path, options = {}) {
  let r;
  try {
    r = await fetch(apiBase() + path, { ...options, headers: withKey(options.headers) });
  } catch (e) {
    throw new ApiError({
      title: 'Cannot reach the API',
      detail: `${apiBase()} did not answer (${e.message}). Check the API URL, and that the server allows this page's origin (CORS).`,
      code: 'network_error',
    });
  }
  if (!r.ok) throw new ApiError(await problemOf(r));
  return r;
}

async function problemOf(r) {
  const text = await r.text().catch(() => '');
  try {
    const p = JSON.parse(text);
    if (p && typeof p === 'object' && p.code) return { ...p, status: r.status };
  } catch {
    // not JSON: fall through
  }
  return { title: `HTTP ${r.status} ${r.statusText}`, detail: text.slice(0, 300), code: `http_${r.status}`, status: r.status };
}

// ------------------------------------------------------------------ parameters from the schema
/** Fill limits, choices and defaults of the parameter fields from the API's OpenAPI document. */
async function loadSchema() {
  let props;
  try {
    const r = await fetch(`${apiBase()}/openapi.json`);
    props = (await r.json()).components.schemas.AnimateParams.properties;
  } catch {
    return; // the fields keep the limits written in the page
  }
  for (const el of $('params').querySelectorAll('[name]')) {
    const spec = props[el.name];
    if (!spec) continue;
    const opts = [spec, ...(spec.anyOf || [])];
    const pick = (k) => opts.map((o) => o[k]).find((v) => v !== undefined);
    if (el.tagName === 'SELECT' && pick('enum')) {
      const current = el.value;
      el.replaceChildren(...pick('enum').map((v) => new Option(v, v)));
      el.value = pick('enum').includes(current) ? current : (spec.default ?? pick('enum')[0]);
    }
    if (el.type === 'number') {
      for (const [attr, key] of [['min', 'minimum'], ['max', 'maximum']]) {
        if (pick(key) !== undefined) el[attr] = pick(key);
      }
      if (spec.default !== undefined && spec.default !== null) el.value = spec.default;
    }
    el.title = spec.description || el.title;
  }
  $('refine-row').hidden = !props.refine;
}

function chromaRgb(hex) {
  const n = parseInt(hex.slice(1), 16);
  return [(n >> 16) & 255, (n >> 8) & 255, n & 255].join(',');
}

/** The form fields to send: empty numbers left to the server's defaults, hidden rows skipped. */
function paramFields() {
  const out = [];
  for (const el of $('params').querySelectorAll('[name]')) {
    if (el.closest('[hidden]')) continue;
    if (el.type === 'checkbox') out.push([el.name, String(el.checked)]);
    else if (el.type === 'color') out.push([el.name, chromaRgb(el.value)]);
    else if (el.value.trim() !== '') out.push([el.name, el.value.trim()]);
  }
  return out;
}

// ------------------------------------------------------------------ status, progress, errors
function setStatus(status, line) {
  document.body.dataset.status = status;
  $('status-line').textContent = line;
}

function showError(problem) {
  const p = problem || {};
  $('error-title').textContent = p.title || 'Something went wrong';
  $('error-detail').textContent = p.detail || p.message || '';
  const code = [p.code && `code: ${p.code}`, p.reason && `reason: ${p.reason}`, p.status && `HTTP ${p.status}`];
  $('error-code').textContent = code.filter(Boolean).join(' · ');
  $('error').hidden = false;
}

function fail(err) {
  const status = err instanceof ApiError ? err.problem.status : undefined;
  setStatus('error', status ? `The server refused the request (HTTP ${status}).` : 'The request did not go through.');
  showError(err instanceof ApiError ? err.problem : { title: 'Something went wrong', detail: String(err) });
  busy(false);
  if (status === 401) $('api-key').focus();
}

function busy(on) {
  $('submit').disabled = on;
  $('cancel').hidden = !on;
  $('cancel').disabled = false;
}

function render(job) {
  state.job = job;
  const { stage, fraction } = job.progress;
  const pct = Math.round(fraction * 100);
  $('progress').hidden = false;
  $('progress').value = fraction;
  document.body.dataset.stage = stage;
  const what = STAGES[stage] || stage;
  const lines = {
    queued: `Queued${job.queue_position != null ? ` (position ${job.queue_position + 1})` : ''}.`,
    running: `Running: ${what} — ${pct}%`,
    succeeded: 'Done.',
    failed: 'The job failed.',
    canceled: 'Canceled.',
  };
  setStatus(job.status, lines[job.status] || job.status);
}

// ------------------------------------------------------------------ a job
async function submit(event) {
  event.preventDefault();
  $('error').hidden = true;
  const mesh = $('mesh').files[0];
  const video = $('video').files[0];
  if (!mesh || !video) {
    setStatus('idle', 'Choose a mesh and a video.');
    showError({ title: 'A file is missing', detail: 'Choose a mesh (.glb) and a video first.' });
    return;
  }
  const body = new FormData();
  body.append('mesh', mesh, mesh.name);
  body.append('video', video, video.name);
  for (const [name, value] of paramFields()) body.append(name, value);
  busy(true);
  $('result').hidden = true;
  delete document.body.dataset.result;
  setStatus('submitting', `Uploading ${mesh.name} and ${video.name}…`);
  try {
    const r = await api('/animate', { method: 'POST', body });
    render(await r.json());
    schedulePoll(0);
  } catch (err) {
    fail(err);
  }
}

function schedulePoll(ms) {
  clearTimeout(state.timer);
  state.timer = setTimeout(poll, ms);
}

async function poll() {
  const id = state.job.id;
  try {
    const job = await (await api(`/jobs/${encodeURIComponent(id)}`)).json();
    if (id !== state.job.id) return;
    render(job);
    if (TERMINAL.has(job.status)) finished(job);
    else schedulePoll(POLL_MS);
  } catch (err) {
    if (err instanceof ApiError && err.problem.status === 503) schedulePoll(2000);
    else fail(err);
  }
}

async function cancel() {
  $('cancel').disabled = true;
  setStatus('canceling', 'Canceling: the job stops at its next stage…');
  try {
    render(await (await api(`/jobs/${encodeURIComponent(state.job.id)}`, { method: 'DELETE' })).json());
  } catch (err) {
    fail(err);
  }
}

async function finished(job) {
  busy(false);
  if (job.status === 'failed') {
    const e = job.error || {};
    showError({ title: 'The job failed', detail: e.message, code: e.code, reason: e.reason });
  } else if (job.status === 'succeeded') {
    try {
      await showResult(job);
    } catch (err) {
      fail(err);
    }
  }
}

async function blobOf(url) {
  return (await api(new URL(url, apiBase()).pathname)).blob();
}

function link(id, blob, name) {
  const a = $(id);
  a.hidden = !blob;
  if (!blob) return;
  const url = URL.createObjectURL(blob);
  state.urls.push(url);
  a.href = url;
  a.download = name;
}

async function showResult(job) {
  setStatus('loading', 'Done. Loading the result…');
  state.urls.forEach((u) => URL.revokeObjectURL(u));
  state.urls = [];
  const out = job.outputs;
  const [glb, report, preview, posed] = await Promise.all([
    blobOf(out.animation),
    blobOf(out.report),
    out.preview ? blobOf(out.preview) : null,
    out.posed ? blobOf(out.posed) : null, // an image job: the mesh in the image's pose
  ]);
  link('dl-glb', glb, `${job.id}_animation.glb`);
  link('dl-posed', posed, `${job.id}_posed.glb`);
  link('dl-report', report, `${job.id}_report.json`);
  link('dl-preview', preview, `${job.id}_preview.mp4`);
  const rep = JSON.parse(await report.text());
  $('summary').textContent = summaryOf(job, rep);

  $('result').hidden = false;
  $('placeholder').hidden = true;
  if (!state.viewer) {
    let Viewer;
    try {
      ({ Viewer } = await import('./viewer.js'));
    } catch (e) {
      throw new ApiError({
        title: 'The viewer could not start',
        detail: `three.js did not load (${e.message}); the server needs its static files installed (make web).`,
      });
    }
    state.viewer = new Viewer($('viewer'));
    state.viewer.onTick = tick;
  }
  const anim = await state.viewer.load(await glb.arrayBuffer());
  const s = $('scrubber');
  s.min = anim.start;
  s.max = anim.end;
  state.viewer.play();
  $('play').textContent = 'Pause';
  setStatus('succeeded', `Done: ${anim.frames} frames, ${(anim.end - anim.start).toFixed(2)} s.`);
  document.body.dataset.result = 'ready';
}

function summaryOf(job, rep) {
  const parts = [];
  if (rep.input?.mesh) parts.push(`${rep.input.mesh.vertices.toLocaleString()} vertices`);
  if (rep.silhouette_iou) parts.push(`mean silhouette IoU ${rep.silhouette_iou.mean.toFixed(3)}`);
  if (job.metrics?.compute_s != null) parts.push(`computed in ${job.metrics.compute_s.toFixed(1)} s`);
  const warn = rep.warnings?.length ? ` Warnings: ${rep.warnings.join('; ')}` : '';
  return `${parts.join(', ')}.${warn}`;
}

// ------------------------------------------------------------------ playback
function tick(t, playing) {
  const s = $('scrubber');
  if (document.activeElement !== s) s.value = t;
  $('time').textContent = `${t.toFixed(2)} s`;
  const v = $('input-video');
  if (v.hidden || v.readyState < 1) return; // a still image has no time to follow
  if (playing) {
    if (v.paused) v.play().catch(() => {});
    if (Math.abs(v.currentTime - t) > 0.15) v.currentTime = t;
  } else {
    if (!v.paused) v.pause();
    if (Math.abs(v.currentTime - t) > 0.01 && !v.seeking) v.currentTime = t;
  }
}

function togglePlay() {
  const v = state.viewer;
  if (!v) return;
  if (v.playing) v.pause();
  else v.play();
  $('play').textContent = v.playing ? 'Pause' : 'Play';
}

function scrub() {
  const v = state.viewer;
  if (!v) return;
  v.pause();
  $('play').textContent = 'Play';
  v.seek(parseFloat($('scrubber').value));
}

// ------------------------------------------------------------------ files
function sizeOf(bytes) {
  if (bytes < 1024) return `${bytes} B`;
  if (bytes < 1 << 20) return `${(bytes / 1024).toFixed(0)} KiB`;
  return `${(bytes / (1 << 20)).toFixed(1)} MiB`;
}

/** Show the chosen video, or a still image (pose retargeting), beside the result. */
function showInput(f) {
  const v = $('input-video');
  const img = $('input-image');
  [v.src, img.src].filter(Boolean).forEach((u) => URL.revokeObjectURL(u));
  const still = f.type.startsWith('image/') || /\.(png|jpe?g|webp)$/i.test(f.name);
  v.hidden = still;
  img.hidden = !still;
  if (still) {
    v.removeAttribute('src');
    img.src = URL.createObjectURL(f);
  } else {
    img.removeAttribute('src');
    v.src = URL.createObjectURL(f);
  }
  $('input-caption').textContent = still ? 'Input image' : 'Input video';
}

function fileInput(kind) {
  const input = $(kind);
  const drop = $(`${kind}-drop`);
  const changed = () => {
    const f = input.files[0];
    $(`${kind}-name`).textContent = f ? `${f.name} (${sizeOf(f.size)})` : 'none';
    drop.classList.toggle('chosen', !!f);
    if (kind === 'video' && f) showInput(f);
  };
  input.addEventListener('change', changed);
  drop.addEventListener('dragover', (e) => {
    e.preventDefault();
    drop.classList.add('over');
  });
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (e) => {
    e.preventDefault();
    drop.classList.remove('over');
    if (e.dataTransfer.files.length) {
      input.files = e.dataTransfer.files;
      changed();
    }
  });
}

// ------------------------------------------------------------------ wiring
function init() {
  const q = new URLSearchParams(window.location.search);
  if (q.get('api')) {
    $('api-url').value = q.get('api');
    $('connection').open = true;
  }
  $('api-key').value = sessionStorage.getItem('rdmesh.apiKey') || '';
  $('api-key').addEventListener('change', () => sessionStorage.setItem('rdmesh.apiKey', $('api-key').value));
  $('api-url').addEventListener('change', loadSchema);
  const seg = document.querySelector('[name=segmentation]');
  const chroma = () => ($('chroma-row').hidden = seg.value !== 'chroma');
  seg.addEventListener('change', chroma);
  fileInput('mesh');
  fileInput('video');
  $('job-form').addEventListener('submit', submit);
  $('cancel').addEventListener('click', cancel);
  $('play').addEventListener('click', togglePlay);
  $('scrubber').addEventListener('input', scrub);
  $('cam-front').addEventListener('click', () => state.viewer?.view('front'));
  $('cam-side').addEventListener('click', () => state.viewer?.view('side'));
  loadSchema().then(chroma);
}

init();
