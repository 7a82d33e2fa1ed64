// The result viewer: an animated GLB (one morph target per frame, one LINEAR weights animation)
// in a three.js scene with orbit controls; time is driven from outside (play/pause, scrubber).
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

export class Viewer {
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    container.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xeef1f5);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x556070, 2.2));
    this.sun = new THREE.DirectionalLight(0xffffff, 1.8);
    this.scene.add(this.sun);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.enableDamping = true;
    this.timer = new THREE.Timer();
    this.timer.connect(document); // no jump after the tab was hidden
    this.playing = false;
    this.time = 0;
    this.start = 0;
    this.end = 0;
    this.onTick = () => {};
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    this.renderer.setAnimationLoop((ms) => this.frame(ms));
  }

  /** Show the GLB in ``buffer`` (ArrayBuffer); returns {start, end, frames} of its animation. */
  async load(buffer) {
    const gltf = await new GLTFLoader().parseAsync(buffer, '');
    if (this.model) this.scene.remove(this.model);
    this.model = gltf.scene;
    this.scene.add(this.model);
    this.morphed = [];
    this.model.traverse((o) => {
      if (o.isMesh && o.morphTargetInfluences?.length) this.morphed.push(o);
    });
    const clip = gltf.animations[0];
    if (!clip) throw new Error('the GLB has no animation');
    const times = clip.tracks[0].times;
    this.start = times[0];
    this.end = times[times.length - 1];
    this.frames = times.length;
    this.mixer = new THREE.AnimationMixer(this.model);
    this.action = this.mixer.clipAction(clip).play();
    const box = this.motionBox();
    this.centre = box.getCenter(new THREE.Vector3());
    this.radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 1e-3);
    this.camera.near = this.radius / 100;
    this.camera.far = this.radius * 100;
    this.view('front');
    this.seek(this.start);
    return { start: this.start, end: this.end, frames: this.frames };
  }

  /** Where the animation goes: 2–98 % quantiles of sampled vertices over sampled frames. */
  motionBox(frames = 8, perFrame = 4000) {
    this.model.updateWorldMatrix(true, true);
    const coords = [[], [], []];
    const v = new THREE.Vector3();
    for (let f = 0; f < frames; f++) {
      this.seek(this.start + ((this.end - this.start) * f) / (frames - 1));
      for (const mesh of this.morphed) {
        const n = mesh.geometry.attributes.position.count;
        const step = Math.max(1, Math.floor((n * this.morphed.length) / perFrame));
        for (let i = 0; i < n; i += step) {
          mesh.localToWorld(mesh.getVertexPosition(i, v));
          coords[0].push(v.x);
          coords[1].push(v.y);
          coords[2].push(v.z);
        }
      }
    }
    const q = (a, p) => a[Math.min(a.length - 1, Math.floor(p * a.length))];
    const lo = [];
    const hi = [];
    for (const a of coords) {
      a.sort((x, y) => x - y);
      lo.push(q(a, 0.02));
      hi.push(q(a, 0.98));
    }
    return new THREE.Box3(new THREE.Vector3(...lo), new THREE.Vector3(...hi));
  }

  /** Camera on the subject's front (+Z, the video's camera) or its left side (+X, view = 90°). */
  view(name) {
    if (!this.centre) return;
    const dir = name === 'side' ? new THREE.Vector3(1, 0, 0) : new THREE.Vector3(0, 0, 1);
    const dist = (this.radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2))) * 1.1;
    this.camera.position.copy(this.centre).addScaledVector(dir, dist);
    this.camera.up.set(0, 1, 0);
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(this.centre);
    this.controls.update();
    this.sun.position.copy(this.camera.position).add(new THREE.Vector3(dist, dist, 0));
  }

  play() {
    this.playing = true;
  }

  pause() {
    this.playing = false;
  }

  /** Show the animation at time ``t`` (seconds of the video's timeline). */
  seek(t) {
    this.time = Math.min(Math.max(t, this.start), this.end);
    if (this.action) {
      // LoopRepeat wraps at the clip's end: stay a hair before it (the last frame, interpolated).
      this.action.time = Math.min(this.time, this.action.getClip().duration - 1e-6);
      this.mixer.update(0);
    }
  }

  /** Morph weights of the first animated mesh (one per frame of the animation). */
  weights() {
    return this.morphed?.length ? Array.from(this.morphed[0].morphTargetInfluences) : [];
  }

  /** World position [x, y, z] of vertex ``i`` of the first animated mesh, morphs applied. */
  vertex(i) {
    const mesh = this.morphed[0];
    const v = mesh.getVertexPosition(i, new THREE.Vector3());
    return mesh.localToWorld(v).toArray();
  }

  resize() {
    const w = Math.max(this.container.clientWidth, 1);
    const h = Math.max(this.container.clientHeight, 1);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  frame(ms) {
    const dt = Math.min(this.timer.update(ms).getDelta(), 0.25);
    if (this.playing && this.action) {
      let t = this.time + dt;
      if (t > this.end) t = this.start + ((t - this.start) % Math.max(this.end - this.start, 1e-6));
      this.seek(t);
    }
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
    if (this.action) this.onTick(this.time, this.playing);
  }
}

