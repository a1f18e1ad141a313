// The image beside the model: axial, coronal and sagittal slices in the model frame.
//
// The bridge serves a copy of the CT/MR the labels were drawn on (image_feed.py; at most 256
// voxels a side, one byte a voxel, value = offset + scale * byte) on its page server and
// announces it with an `image` text message; the page fetches it.  The page holds it as a 3-D texture; each slice is a quad through the
// image's box whose fragments look the texture up at their own model-frame position (so any
// direction matrix is honoured), with window/level in the image's own units.  The mesh's
// intersection with each shown slice is drawn on it, from the deformed surface (Surface.section),
// and an inset draws the active slice face-on, where a vertical drag moves it.

import * as THREE from 'three';

export const AXES = ['sagittal', 'coronal', 'axial']; // normals along the model frame's x, y, z (LPS)
const IN_PLANE = [[1, 2], [0, 2], [0, 1]]; // per slice: the model-frame axes of its quad's width and height
const OUTLINE_PERIOD_MS = 100; // the outlines follow the deforming heart at most this often
const INSET_FRACTION = 0.34;   // the inset's side, of the view's smaller side

const VERTEX = `
varying vec3 vWorld;
void main() {
  vec4 world = modelMatrix * vec4(position, 1.0);
  vWorld = world.xyz;
  gl_Position = projectionMatrix * viewMatrix * world;
}`;
const FRAGMENT = `
precision highp sampler3D;
uniform sampler3D volume;
uniform mat4 worldToTexture;
uniform float low;   // window start, in texture units (byte / 255)
uniform float high;  // window end
varying vec3 vWorld;
void main() {
  vec3 t = (worldToTexture * vec4(vWorld, 1.0)).xyz;
  if (any(lessThan(t, vec3(0.0))) || any(greaterThan(t, vec3(1.0)))) discard;
  float grey = clamp((texture(volume, t).r - low) / max(high - low, 1e-6), 0.0, 1.0);
  gl_FragColor = vec4(vec3(grey), 1.0);
}`;

function finiteArray(value, length) {
  return Array.isArray(value) && value.length === length && value.every((v) => typeof v === 'number' && Number.isFinite(v));
}

/** Why an image message cannot be used, or null. */
export function imageProblem(message) {
  if (typeof message.url !== 'string' || !message.url.startsWith('/image/')) return 'no image url';
  if (!Array.isArray(message.shape) || message.shape.length !== 3
      || !message.shape.every((n) => Number.isInteger(n) && n > 0 && n <= 1024)) return 'bad shape';
  if (!finiteArray(message.spacing, 3) || message.spacing.some((s) => s <= 0)) return 'bad spacing';
  if (!finiteArray(message.origin, 3)) return 'bad origin';
  if (!Array.isArray(message.direction) || message.direction.length !== 3
      || !message.direction.every((row) => finiteArray(row, 3))) return 'bad direction';
  if (!(Number.isFinite(message.scale) && message.scale > 0 && Number.isFinite(message.offset))) return 'bad scale';
  if (message.bytes !== message.shape[0] * message.shape[1] * message.shape[2]) return 'size does not match the shape';
  if (!Number.isInteger(message.part_bytes) || message.part_bytes <= 0) return 'bad part size';
  return null;
}

/** The image copy, fetched part by part (`<url>/<k>`, `part_bytes` each; server.py says why), each
 * part tried up to three times; `progress(bytes)` after each. */
async function fetchParts({ url, bytes, part_bytes: partBytes }, progress) {
  const voxels = new Uint8Array(bytes);
  for (let k = 0, start = 0; start < bytes; k++, start += partBytes) {
    const expected = Math.min(partBytes, bytes - start);
    for (let attempt = 1; ; attempt++) {
      try {
        const response = await fetch(`${url}/${k}`, { credentials: 'same-origin' });
        if (!response.ok) throw new Error(`HTTP ${response.status}`);
        const part = new Uint8Array(await response.arrayBuffer());
        if (part.byteLength !== expected) throw new Error(`part ${k}: ${part.byteLength} of ${expected} bytes`);
        voxels.set(part, start);
        break;
      } catch (error) {
        if (attempt >= 3) throw error;
        console.warn(`image: part ${k}, try ${attempt}: ${error.message}; again`);
      }
    }
    progress(start + expected);
  }
  return voxels;
}

export class Slices {
  /**
   * @param {object} o scene; controls (HTMLElement); section (the panel section to unhide);
   *   surface() -> Surface or null; faceShown(f) -> bool; colourOfFace(f) -> [r, g, b] (0-255);
   *   heartBox() -> Box3 of the model (the slices are drawn across it, not the whole scan)
   */
  constructor({ scene, controls, section, surface, faceShown, colourOfFace, heartBox }) {
    this.heartBox = heartBox;
    this.scene = scene;
    this.controls = controls;
    this.section = section;
    this.surface = surface;
    this.faceShown = faceShown;
    this.colourOfFace = colourOfFace;
    this.image = null;          // {meta, voxels (Uint8Array), texture, worldToIndex, box}
    this.slices = [];           // per axis: {axis, position, shown, quad, outline, segments, slider}
    this.active = 2;            // the inset shows this slice
    this.inset = true;
    this.window = null;         // {level, width} in image units
    this.loads = 0;
    this.problem = '';
    this.incoming = null;       // the image being fetched: {url, bytes, received}
    this._outlineAt = 0;
    this._outlineSerial = -1;
    this.insetCamera = new THREE.OrthographicCamera(-1, 1, 1, -1, -10, 10);
  }

  /** The bridge's `image` message: fetch the copy and show it. */
  async onMessage(message) {
    const problem = imageProblem(message);
    if (problem) { this.problem = problem; console.warn(`image: ${problem}; not shown`); return; }
    const incoming = { url: message.url, bytes: message.bytes, received: 0 };
    this.incoming = incoming;
    let voxels;
    try {
      voxels = await fetchParts(message, (received) => { incoming.received = received; });
    } catch (error) {
      this.problem = `fetch failed: ${error.message}`;
      console.warn('image:', this.problem);
      return;
    } finally {
      if (this.incoming === incoming) this.incoming = null;
    }
    this.load(message, voxels);
  }

  load(meta, voxels) {
    this.drop();
    const [nx, ny, nz] = meta.shape;
    const texture = new THREE.Data3DTexture(voxels, nx, ny, nz);
    texture.format = THREE.RedFormat;
    texture.type = THREE.UnsignedByteType;
    texture.minFilter = texture.magFilter = THREE.LinearFilter;
    texture.unpackAlignment = 1;
    texture.needsUpdate = true;
    // model frame -> voxel index: D^T (p - origin) / spacing (D orthonormal; its columns are the axes)
    const d = meta.direction, s = meta.spacing, o = new THREE.Vector3(...meta.origin);
    const rotation = new THREE.Matrix4().set(
      d[0][0], d[1][0], d[2][0], 0, d[0][1], d[1][1], d[2][1], 0, d[0][2], d[1][2], d[2][2], 0, 0, 0, 0, 1);
    const worldToIndex = new THREE.Matrix4().makeScale(1 / s[0], 1 / s[1], 1 / s[2])
      .multiply(rotation).multiply(new THREE.Matrix4().makeTranslation(-o.x, -o.y, -o.z));
    const worldToTexture = new THREE.Matrix4().makeScale(1 / nx, 1 / ny, 1 / nz)
      .multiply(new THREE.Matrix4().makeTranslation(0.5, 0.5, 0.5)).multiply(worldToIndex);
    const box = new THREE.Box3(), indexToWorld = worldToIndex.clone().invert();
    for (let k = 0; k < 8; k++) {
      box.expandByPoint(new THREE.Vector3(k & 1 ? nx - 0.5 : -0.5, k & 2 ? ny - 0.5 : -0.5, k & 4 ? nz - 0.5 : -0.5)
        .applyMatrix4(indexToWorld));
    }
    this.image = { meta, voxels, texture, worldToIndex, worldToTexture, box };
    this.window = { level: meta.offset + meta.scale * 127.5, width: meta.scale * 255 };
    const centre = this.drawnBox(box).getCenter(new THREE.Vector3());
    this.slices = AXES.map((name, axis) => {
      const material = new THREE.ShaderMaterial({
        uniforms: { volume: { value: texture }, worldToTexture: { value: worldToTexture }, low: { value: 0 }, high: { value: 1 } },
        vertexShader: VERTEX, fragmentShader: FRAGMENT, side: THREE.DoubleSide });
      const quad = new THREE.Mesh(new THREE.PlaneGeometry(1, 1), material);
      // PlaneGeometry lies in its xy plane: turn it so that its normal is this slice's axis
      if (axis === 0) quad.rotation.set(0, Math.PI / 2, Math.PI / 2);
      else if (axis === 1) quad.rotation.set(Math.PI / 2, 0, 0);
      quad.layers.enable(1 + axis);
      quad.frustumCulled = false;
      const outline = new THREE.LineSegments(new THREE.BufferGeometry(),
        new THREE.LineBasicMaterial({ vertexColors: true, depthTest: false }));
      outline.renderOrder = 6;
      outline.layers.enable(1 + axis);
      outline.frustumCulled = false;
      this.scene.add(quad, outline);
      return { axis, name, position: centre.getComponent(axis), shown: axis === 2, quad, outline, segments: 0 };
    });
    this.applyWindow();
    this.loads++;
    this.problem = '';
    this.renderControls();
    this.fit();
  }

  /** Size the slices to the drawn box (at load, and for each model: the image may come first). */
  fit() {
    if (!this.image) return;
    // A scan's box is far wider than the heart (MM-WHS: 250 mm against 120 mm): each slice is drawn
    // across the heart's box and a margin, the part anyone looks at, at a fraction of the fragments
    const shown = this.drawnBox(this.image.box);
    const centre = shown.getCenter(new THREE.Vector3()), size = shown.getSize(new THREE.Vector3());
    for (const slice of this.slices) {
      const [u, v] = IN_PLANE[slice.axis];
      slice.quad.scale.set(size.getComponent(u), size.getComponent(v), 1);
      slice.quad.position.copy(centre);
    }
    this.place();
  }

  /** The part of the image's box the slices cover: the heart's box grown by half, within the image. */
  drawnBox(box) {
    const heart = this.heartBox();
    if (!heart || heart.isEmpty()) return box.clone();
    const grown = heart.clone().expandByVector(heart.getSize(new THREE.Vector3()).multiplyScalar(0.25));
    const shown = grown.intersect(box);
    return shown.isEmpty() ? box.clone() : shown;
  }

  drop() {
    for (const slice of this.slices) {
      this.scene.remove(slice.quad, slice.outline);
      slice.quad.geometry.dispose(); slice.quad.material.dispose(); slice.outline.geometry.dispose();
    }
    this.slices = [];
    if (this.image) this.image.texture.dispose();
    this.image = null;
  }

  /** Move slice `axis` to `position` (metres along its axis, clamped to the image). */
  set(axis, position) {
    const slice = this.slices[axis];
    if (!slice || !Number.isFinite(position)) return false;
    const box = this.image.box;
    slice.position = Math.min(box.max.getComponent(axis), Math.max(box.min.getComponent(axis), position));
    this.place();
    return true;
  }

  show(axis, shown) {
    const slice = this.slices[axis];
    if (!slice) return false;
    slice.shown = !!shown;
    if (shown) this.active = axis;
    this.place();
    this.renderControls();
    return true;
  }

  /** Window/level in image units (what the file holds: HU for a CT). */
  setWindow(level, width) {
    if (!this.image || !Number.isFinite(level) || !(Number.isFinite(width) && width > 0)) return false;
    this.window = { level, width };
    this.applyWindow();
    return true;
  }

  applyWindow() {
    const { scale, offset } = this.image.meta, { level, width } = this.window;
    const toTexture = (value) => (value - offset) / (scale * 255);
    for (const slice of this.slices) {
      slice.quad.material.uniforms.low.value = toTexture(level - width / 2);
      slice.quad.material.uniforms.high.value = toTexture(level + width / 2);
    }
  }

  place() {
    for (const slice of this.slices) {
      slice.quad.position.setComponent(slice.axis, slice.position);
      slice.quad.visible = slice.outline.visible = slice.shown;
      if (slice.slider) slice.slider.value = String(slice.position);
    }
    this._outlineSerial = -1; // the outline at the new place
  }

  /** The byte at model-frame point p (nearest voxel; null outside): what the slice samples there. */
  valueAt(p) {
    if (!this.image) return null;
    const ijk = new THREE.Vector3(...p).applyMatrix4(this.image.worldToIndex);
    const [nx, ny, nz] = this.image.meta.shape;
    const i = Math.round(ijk.x), j = Math.round(ijk.y), k = Math.round(ijk.z);
    if (i < 0 || j < 0 || k < 0 || i >= nx || j >= ny || k >= nz) return null;
    return this.image.voxels[i + nx * (j + ny * k)];
  }

  /** Each frame: the outlines where the deformed surface crosses the shown slices (at most every 100 ms). */
  update(now) {
    const surface = this.surface();
    if (!surface || !this.slices.length) return;
    if (surface.serial === this._outlineSerial || now - this._outlineAt < OUTLINE_PERIOD_MS) return;
    this._outlineSerial = surface.serial;
    this._outlineAt = now;
    const normal = new THREE.Vector3();
    for (const slice of this.slices) {
      if (!slice.shown) continue;
      normal.set(0, 0, 0).setComponent(slice.axis, 1);
      const { points, faces } = surface.section(normal, slice.position, this.faceShown);
      const colours = new Float32Array(points.length);
      faces.forEach((f, n) => {
        const rgb = this.colourOfFace(f);
        for (let end = 0; end < 2; end++) for (let c = 0; c < 3; c++) colours[6 * n + 3 * end + c] = rgb[c] / 255;
      });
      const geometry = slice.outline.geometry;
      geometry.setAttribute('position', new THREE.BufferAttribute(points, 3));
      geometry.setAttribute('color', new THREE.BufferAttribute(colours, 3));
      geometry.computeBoundingSphere();
      slice.segments = faces.length;
    }
  }

  /** The inset's rectangle in CSS pixels from the top-left, or null when there is none. */
  insetRect(width, height) {
    const slice = this.slices[this.active];
    if (!this.inset || !slice || !slice.shown) return null;
    const side = Math.round(INSET_FRACTION * Math.min(width, height));
    return { x: width - side - 8, y: height - side - 40, w: side, h: side };
  }

  /** Draw the active slice face-on in the inset (after the main view). */
  renderInset(renderer, width, height) {
    const rect = this.insetRect(width, height);
    if (!rect) return;
    const slice = this.slices[this.active];
    const centre = this.drawnBox(this.image.box).getCenter(new THREE.Vector3());
    const half = 0.5 * this.insetExtent();
    const camera = this.insetCamera;
    camera.left = -half; camera.right = half; camera.top = half; camera.bottom = -half;
    const eye = centre.clone().setComponent(slice.axis, slice.position);
    const offset = new THREE.Vector3().setComponent(slice.axis, slice.axis === 2 ? 1 : -1);
    camera.position.copy(eye).add(offset);
    camera.up.set(0, 0, 0).setComponent(slice.axis === 2 ? 1 : 2, slice.axis === 2 ? -1 : 1);
    camera.lookAt(eye);
    camera.near = 0.5; camera.far = 1.5;
    camera.updateProjectionMatrix();
    camera.layers.set(1 + slice.axis);
    renderer.setScissorTest(true);
    renderer.setViewport(rect.x, height - rect.y - rect.h, rect.w, rect.h);
    renderer.setScissor(rect.x, height - rect.y - rect.h, rect.w, rect.h);
    renderer.render(this.scene, camera);
    renderer.setScissorTest(false);
    renderer.setViewport(0, 0, width, height);
  }

  /** A vertical drag of `dy` CSS px in the inset moves the active slice (up: towards +axis). */
  dragInset(dy, rectHeight) {
    const slice = this.slices[this.active];
    if (!slice) return;
    this.set(this.active, slice.position - dy * this.insetExtent() / rectHeight);
  }

  /** The model-frame size [m] the inset's side spans (its square around the drawn box). */
  insetExtent() {
    const slice = this.slices[this.active];
    if (!slice) return 0;
    const size = this.drawnBox(this.image.box).getSize(new THREE.Vector3());
    const [u, v] = IN_PLANE[slice.axis];
    return Math.max(size.getComponent(u), size.getComponent(v));
  }

  state() {
    return {
      loaded: !!this.image, loads: this.loads, problem: this.problem, active: this.active, inset: this.inset,
      fetching: this.incoming,
      window: this.window, meta: this.image ? this.image.meta : null,
      insetExtent: this.image ? this.insetExtent() : 0,
      slices: this.slices.map((s) => ({ name: s.name, position: s.position, shown: s.shown, segments: s.segments })),
    };
  }

  renderControls() {
    this.section.hidden = !this.image;
    this.controls.replaceChildren();
    if (!this.image) return;
    const box = this.image.box;
    for (const slice of this.slices) {
      const row = document.createElement('div');
      row.className = 'slider';
      row.dataset.axis = slice.name;
      const label = document.createElement('label');
      const show = document.createElement('input');
      show.type = 'checkbox';
      show.checked = slice.shown;
      show.addEventListener('change', () => this.show(slice.axis, show.checked));
      label.append(show, ` ${slice.name}`);
      const slider = document.createElement('input');
      slider.type = 'range';
      slider.min = String(box.min.getComponent(slice.axis));
      slider.max = String(box.max.getComponent(slice.axis));
      slider.step = String(Math.min(...this.image.meta.spacing) / 2);
      slider.value = String(slice.position);
      slider.addEventListener('input', () => { this.active = slice.axis; this.set(slice.axis, Number(slider.value)); });
      slice.slider = slider;
      row.append(label, slider);
      this.controls.append(row);
    }
    const { scale, offset } = this.image.meta;
    for (const [name, key, min, max] of [['level', 'level', offset, offset + 255 * scale],
                                         ['window', 'width', scale, 255 * scale * 2]]) {
      const row = document.createElement('div');
      row.className = 'slider';
      row.dataset.control = name;
      const label = document.createElement('label');
      label.textContent = name;
      const slider = document.createElement('input');
      slider.type = 'range';
      slider.min = String(min); slider.max = String(max); slider.step = String(scale);
      slider.value = String(this.window[key]);
      slider.addEventListener('input', () => this.setWindow(key === 'level' ? Number(slider.value) : this.window.level,
                                                            key === 'width' ? Number(slider.value) : this.window.width));
      row.append(label, slider);
      this.controls.append(row);
    }
  }
}
