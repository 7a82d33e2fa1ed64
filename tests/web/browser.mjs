// Browser checks of the try-it page, in headless Chromium through playwright-core.
// Run by tests/web/test_page.py:  node browser.mjs SCENARIO CONFIG_JSON
// (SCENARIO: happy | errors | image). Prints one JSON line of measured figures; any failed check
// throws, so the process exits non-zero with the reason on stderr.
import assert from 'node:assert/strict';
import { mkdirSync, readFileSync } from 'node:fs';
import { createRequire } from 'node:module';
import { basename, dirname, join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const require = createRequire(join(resolve(here, '..', '..', 'web'), 'package.json'));
const { chromium } = require('playwright-core');

const [scenario, configJson] = process.argv.slice(2);
const cfg = JSON.parse(configJson);
mkdirSync(cfg.artifacts, { recursive: true });
const shot = (name) => join(cfg.artifacts, `${name}.png`);

async function open(browser, url, logs) {
  const page = await browser.newPage({ viewport: { width: 1200, height: 760 } });
  page.on('console', (m) => logs.push(`console.${m.type()}: ${m.text()}`));
  page.on('pageerror', (e) => logs.push(`pageerror: ${e.message}`));
  page.on('requestfailed', (r) => logs.push(`requestfailed: ${r.url()} ${r.failure()?.errorText}`));
  await page.goto(url);
  // The parameter fields are filled from /openapi.json (steps min 2, segmentation choices).
  await page.waitForFunction(() => document.querySelector('[name=steps]').title.includes('Sampler'));
  return page;
}

async function choose(page, mesh, video) {
  await page.setInputFiles('#mesh', mesh);
  await page.setInputFiles('#video', video);
}

/** Drag and drop a file from disk onto ``selector`` (a DataTransfer built in the page). */
async function drop(page, selector, path) {
  const data = readFileSync(path).toString('base64');
  const transfer = await page.evaluateHandle(
    ([data, name]) => {
      const dt = new DataTransfer();
      const bytes = Uint8Array.from(atob(data), (c) => c.charCodeAt(0));
      dt.items.add(new File([bytes], name));
      return dt;
    },
    [data, basename(path)],
  );
  await page.dispatchEvent(selector, 'dragover', { dataTransfer: transfer });
  await page.dispatchEvent(selector, 'drop', { dataTransfer: transfer });
}

async function errorShown(page) {
  await page.waitForSelector('#error:not([hidden])');
  return page.evaluate(() => ({
    status: document.body.dataset.status,
    title: document.getElementById('error-title').textContent,
    detail: document.getElementById('error-detail').textContent,
    code: document.getElementById('error-code').textContent,
  }));
}

const viewerState = (page) =>
  page.evaluate(() => {
    const v = window.rdmesh.viewer;
    const w = v.weights();
    const video = document.getElementById('input-video');
    return {
      time: v.time,
      playing: v.playing,
      frame: w.indexOf(Math.max(...w)),
      weights: w,
      videoTime: video.currentTime,
      videoReady: video.readyState,
      scrubber: parseFloat(document.getElementById('scrubber').value),
    };
  });

/** Positions of every ``step``-th vertex of the first animated mesh, morphs applied. */
const vertices = (page, step) =>
  page.evaluate((step) => {
    const v = window.rdmesh.viewer;
    const n = v.morphed[0].geometry.attributes.position.count;
    const out = [];
    for (let i = 0; i < n; i += step) out.push(...v.vertex(i));
    return out;
  }, step);

async function scrubTo(page, t) {
  await page.$eval(
    '#scrubber',
    (s, t) => {
      s.value = t;
      s.dispatchEvent(new Event('input', { bubbles: true }));
    },
    t,
  );
  // The input video follows the scrubber (seeked to the same time).
  await page.waitForFunction(
    (t) => {
      const v = document.getElementById('input-video');
      return !v.seeking && Math.abs(v.currentTime - t) < 0.05;
    },
    t,
    { timeout: 10_000 },
  );
  await page.waitForTimeout(100); // a rendered frame at the new time
}

function maxDistance(a, b) {
  let d = 0;
  for (let i = 0; i < a.length; i += 3) {
    d = Math.max(d, Math.hypot(a[i] - b[i], a[i + 1] - b[i + 1], a[i + 2] - b[i + 2]));
  }
  return d;
}

const differentBytes = (a, b) => a.length !== b.length || !a.equals(b);

async function happy(browser, logs) {
  const figures = {};
  const page = await open(browser, cfg.page, logs);
  // Choices come from the API's schema: segmentation, and refinement once the API has it.
  const fields = await page.evaluate(async () => {
    const props = (await (await fetch('/openapi.json')).json()).components.schemas.AnimateParams.properties;
    const enumOf = (s) => s && (s.enum || (s.anyOf || []).map((o) => o.enum).find(Boolean));
    const shown = (name) => {
      const el = document.querySelector(`[name=${name}]`);
      return { visible: !el.closest('[hidden]'), options: Array.from(el.options || [], (o) => o.value) };
    };
    return {
      segmentation: { want: enumOf(props.segmentation), ...shown('segmentation') },
      refine: { want: enumOf(props.refine) || null, ...shown('refine') },
    };
  });
  assert.deepEqual(fields.segmentation.options, fields.segmentation.want);
  assert.equal(fields.refine.visible, fields.refine.want !== null, 'refinement offered iff the API has it');
  if (fields.refine.want) assert.deepEqual(fields.refine.options, fields.refine.want);
  figures.refine_offered = fields.refine.want;

  await page.fill('#api-key', cfg.key);
  await choose(page, cfg.mesh, cfg.video);
  await page.fill('[name=steps]', String(cfg.steps));
  if (fields.refine.want) await page.selectOption('[name=refine]', 'off'); // a short job
  await page.waitForFunction(() => document.getElementById('input-video').readyState >= 2);
  await page.screenshot({ path: shot('idle'), fullPage: true });

  const t0 = Date.now();
  await page.click('#submit');
  // Mid-job: running, the bar part-way, the stage named in the status line.
  await page.waitForFunction(
    () => {
      const p = document.getElementById('progress');
      return document.body.dataset.status === 'running' && p.value > 0.1 && p.value < 0.9;
    },
    null,
    { timeout: 120_000, polling: 50 },
  );
  const mid = await page.evaluate(() => ({
    value: document.getElementById('progress').value,
    line: document.getElementById('status-line').textContent,
    cancelVisible: !document.getElementById('cancel').hidden,
  }));
  await page.screenshot({ path: shot('running'), fullPage: true });
  assert.match(mid.line, /^Running: .+ — \d+%$/);
  assert.ok(mid.cancelVisible, 'no Cancel button while running');
  figures.progress_mid = mid.value;

  await page.waitForSelector('body[data-result=ready]', { timeout: 180_000 });
  figures.job_s = (Date.now() - t0) / 1000;
  const job = await page.evaluate(() => window.rdmesh.job);
  assert.equal(job.status, 'succeeded');
  assert.equal(job.params.steps, cfg.steps);
  if (fields.refine.want) assert.equal(job.params.refine, 'off');
  figures.stages_s = job.metrics.stages_s;

  // Playing: the morph weights change over time and the input video runs alongside.
  const a = await viewerState(page);
  await page.waitForTimeout(700);
  const b = await viewerState(page);
  assert.ok(a.playing && b.playing, 'the result does not play on its own');
  assert.ok(a.weights.length > 1, `the mesh has ${a.weights.length} morph targets`);
  assert.notDeepEqual(a.weights, b.weights, 'morph weights did not change while playing');
  assert.notEqual(a.frame, b.frame, 'the shown frame did not change while playing');
  assert.ok(b.videoReady >= 2 && Math.abs(b.videoTime - b.time) < 0.4, `video at ${b.videoTime}, mesh at ${b.time}`);
  figures.frames_played = [a.frame, b.frame];
  await page.screenshot({ path: shot('result'), fullPage: true });

  // Pause, then the scrubber moves the mesh (vertices, weights, pixels) and the video.
  await page.click('#play');
  assert.equal(await page.textContent('#play'), 'Play');
  const range = await page.$eval('#scrubber', (s) => [parseFloat(s.min), parseFloat(s.max)]);
  const n = await page.evaluate(() => window.rdmesh.viewer.morphed[0].geometry.attributes.position.count);
  const step = Math.max(1, Math.floor(n / 2000));
  await scrubTo(page, range[0]);
  const first = { state: await viewerState(page), verts: await vertices(page, step) };
  const firstPixels = await page.locator('#viewer canvas').screenshot();
  const tEnd = range[0] + 0.75 * (range[1] - range[0]);
  await scrubTo(page, tEnd);
  const later = { state: await viewerState(page), verts: await vertices(page, step) };
  const laterPixels = await page.locator('#viewer canvas').screenshot();
  assert.ok(!later.state.playing, 'scrubbing did not pause');
  assert.ok(Math.abs(later.state.time - tEnd) < 1e-6, `mesh at ${later.state.time}, scrubbed to ${tEnd}`);
  assert.notEqual(first.state.frame, later.state.frame);
  const moved = maxDistance(first.verts, later.verts);
  assert.ok(moved > 0, 'no vertex moved between two scrubber positions');
  assert.ok(differentBytes(firstPixels, laterPixels), 'the canvas shows the same picture at both times');
  figures.scrub_max_vertex_move = moved;
  figures.vertices = n;

  // Front and side cameras: different pictures.
  await page.click('#cam-side');
  await page.waitForTimeout(100);
  const sidePixels = await page.locator('#viewer canvas').screenshot();
  const cam = await page.evaluate(() => window.rdmesh.viewer.camera.position.toArray());
  await page.click('#cam-front');
  await page.waitForTimeout(100);
  const frontPixels = await page.locator('#viewer canvas').screenshot();
  assert.ok(differentBytes(sidePixels, frontPixels), 'front and side cameras show the same picture');
  const front = await page.evaluate(() => window.rdmesh.viewer.camera.position.toArray());
  assert.ok(Math.abs(cam[0]) > Math.abs(cam[2]) && Math.abs(front[2]) > Math.abs(front[0]), 'camera buttons');

  // Downloads: blob links holding the API's files (the key went with the requests).
  const dl = await page.evaluate(async () => {
    const get = async (id) => {
      const a = document.getElementById(id);
      const buf = new Uint8Array(await (await fetch(a.href)).arrayBuffer());
      return { hidden: a.hidden, download: a.download, bytes: buf.length, head: Array.from(buf.slice(0, 12)) };
    };
    return { glb: await get('dl-glb'), preview: await get('dl-preview'), report: await get('dl-report') };
  });
  assert.equal(String.fromCharCode(...dl.glb.head.slice(0, 4)), 'glTF');
  assert.equal(String.fromCharCode(...dl.preview.head.slice(4, 8)), 'ftyp');
  assert.equal(String.fromCharCode(dl.report.head[0]), '{');
  assert.ok(dl.glb.download.endsWith('_animation.glb') && !dl.preview.hidden);
  figures.downloads = { glb: dl.glb.bytes, preview: dl.preview.bytes, report: dl.report.bytes, job: job.id };
  await page.close();
  return figures;
}

/** A still image instead of a video: the page shows it, runs the job and offers posed.glb. */
async function image(browser, logs) {
  const figures = {};
  const page = await open(browser, cfg.page, logs);
  await page.fill('#api-key', cfg.key);
  await choose(page, cfg.mesh, cfg.image);
  await page.fill('[name=steps]', String(cfg.steps));
  if (await page.$('[name=refine]')) await page.selectOption('[name=refine]', 'off');
  const shown = await page.evaluate(() => ({
    imageHidden: document.getElementById('input-image').hidden,
    videoHidden: document.getElementById('input-video').hidden,
    caption: document.getElementById('input-caption').textContent,
  }));
  assert.deepEqual(shown, { imageHidden: false, videoHidden: true, caption: 'Input image' });
  await page.waitForFunction(() => document.getElementById('input-image').naturalWidth > 0);
  await page.click('#submit');
  await page.waitForSelector('body[data-result=ready]', { timeout: 180_000 });
  const job = await page.evaluate(() => window.rdmesh.job);
  assert.equal(job.status, 'succeeded');
  assert.ok(job.outputs.posed, 'an image job lists posed.glb');
  const a = await viewerState(page);
  await page.waitForTimeout(500);
  const b = await viewerState(page);
  assert.ok(a.weights.length > 1, `the transition has ${a.weights.length} morph targets`);
  const dl = await page.evaluate(async () => {
    const a = document.getElementById('dl-posed');
    const buf = new Uint8Array(await (await fetch(a.href)).arrayBuffer());
    return { hidden: a.hidden, download: a.download, bytes: buf.length, head: String.fromCharCode(...buf.slice(0, 4)) };
  });
  assert.ok(!dl.hidden && dl.download.endsWith('_posed.glb') && dl.head === 'glTF', JSON.stringify(dl));
  await page.screenshot({ path: shot('image'), fullPage: true });
  figures.frames_played = [a.frame, b.frame];
  figures.downloads = { posed: dl.bytes, job: job.id };
  await page.close();
  return figures;
}

async function errors(browser, logs) {
  const figures = {};
  const page = await open(browser, cfg.page, logs);
  assert.notEqual(new URL(cfg.page).origin, new URL(cfg.api).origin, 'the page must come from another origin');

  // No key: the API's 401 problem document, in words.
  await choose(page, cfg.mesh, cfg.video);
  await page.fill('[name=steps]', String(cfg.steps));
  await page.click('#submit');
  const noKey = await errorShown(page);
  assert.equal(noKey.status, 'error');
  assert.equal(noKey.title, cfg.expect.unauthorized.title);
  assert.equal(noKey.detail, cfg.expect.unauthorized.detail);
  assert.ok(noKey.code.includes('code: unauthorized') && noKey.code.includes('HTTP 401'), noKey.code);

  // A bad mesh, dropped on the mesh box: the validator's code, reason and message.
  await page.fill('#api-key', cfg.key);
  await drop(page, '#mesh-drop', cfg.bad_mesh);
  assert.equal(await page.$eval('#mesh', (i) => i.files[0].name), basename(cfg.bad_mesh));
  await page.click('#submit'); // hides the previous error before it returns
  const bad = await errorShown(page);
  const want = cfg.expect.bad_mesh;
  assert.equal(bad.title, want.title);
  assert.equal(bad.detail, want.detail);
  assert.equal(bad.code, `code: ${want.code} · reason: ${want.reason} · HTTP ${want.status}`);
  await page.screenshot({ path: shot('error'), fullPage: true });
  figures.bad_mesh = bad;

  // A bad parameter (the page leaves the range check to the server).
  await page.setInputFiles('#mesh', cfg.mesh);
  await page.fill('[name=steps]', '1');
  await page.click('#submit'); // hides the previous error before it returns
  const badParam = await errorShown(page);
  assert.ok(badParam.code.startsWith('code: invalid_parameters'), badParam.code);
  assert.match(badParam.detail, /steps/);

  // Cancel while running (GET and DELETE across origins, with the key).
  await page.fill('[name=steps]', String(cfg.steps));
  await page.click('#submit');
  await page.waitForSelector('body[data-status=running]', { timeout: 120_000 });
  await page.click('#cancel');
  await page.waitForSelector('body[data-status=canceled]', { timeout: 60_000 });
  const canceled = await page.evaluate(() => ({
    job: window.rdmesh.job,
    cancelHidden: document.getElementById('cancel').hidden,
    submitEnabled: !document.getElementById('submit').disabled,
  }));
  assert.equal(canceled.job.status, 'canceled');
  assert.ok(canceled.cancelHidden && canceled.submitEnabled);
  figures.canceled = { job: canceled.job.id, stage: canceled.job.progress.stage };
  await page.close();
  return figures;
}

const browser = await chromium.launch({
  executablePath: cfg.chromium,
  headless: true,
  args: ['--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
});
const logs = [];
try {
  const webgl = await (await browser.newPage()).evaluate(() => !!document.createElement('canvas').getContext('webgl2'));
  assert.ok(webgl, 'no WebGL2 in this Chromium');
  const figures = await { happy, errors, image }[scenario](browser, logs);
  const crashes = logs.filter((l) => l.startsWith('pageerror'));
  assert.deepEqual(crashes, [], 'uncaught errors in the page');
  console.log(JSON.stringify({ scenario, browser: browser.version(), ...figures, logs }));
} catch (e) {
  console.error(logs.join('\n'));
  throw e;
} finally {
  await browser.close();
}
