// Clip planes: up to three, placed and dragged with a finger or the mouse, capped by the cross-section.
//
// Planes live in the model's *rest* frame: every surface fragment is kept or dropped by where its
// material sat at rest (the vertex shader passes the unskinned position on), so the opening is
// carried and stretched with the tissue as it is pulled.  The surface is only the heart's outside
// (labels meet inside it without a surface between them), so the cut is capped with what the
// bridge makes from the voxels (caps.py, a "PLPC" frame answering this page's view message): a
// grid of cells on the rest plane in each voxel's structure colour, skinned to the particles, so
// a wall's thickness shows and follows the deformation too.

import * as THREE from 'three';

const CAP_MAGIC = 0x43504c50; // "PLPC"
export const MAX_PLANES = 3;
const CAP_SHADE = 0.82;       // caps a little darker than the surface: the cut face reads as cut
const VIEW_PERIOD_MS = 100;   // at most this often a view message while a plane is dragged

function injectRestClip(shader, uniforms) {
  shader.uniforms.uRestClip = uniforms.uRestClip;
  shader.uniforms.uRestClipCount = uniforms.uRestClipCount;
  shader.vertexShader = shader.vertexShader
    .replace('#include <clipping_planes_pars_vertex>', '#include <clipping_planes_pars_vertex>\nvarying vec3 vRestPos;')
    .replace('#include <begin_vertex>', '#include <begin_vertex>\nvRestPos = position;');
  shader.fragmentShader = shader.fragmentShader
    .replace('#include <clipping_planes_pars_fragment>',
      '#include <clipping_planes_pars_fragment>\nvarying vec3 vRestPos;\nuniform vec4 uRestClip[3];\nuniform int uRestClipCount;')
    .replace('#include <clipping_planes_fragment>', '#include <clipping_planes_fragment>\n'
      + 'for (int i = 0; i < 3; i++) { if (i < uRestClipCount && dot(vRestPos, uRestClip[i].xyz) + uRestClip[i].w < 0.0) discard; }');
}

function clipUniforms() {
  return { uRestClip: { value: [0, 1, 2].map(() => new THREE.Vector4(0, 0, 1, 1e9)) }, uRestClipCount: { value: 0 } };
}

/** {version, caps: [{plane, cellsU, cellsV, origin, axisU, axisV, corners, skinIndex, skinWeight, cells, cellStructure}]} */
export function parseCaps(buffer) {
  const dv = new DataView(buffer);
  if (buffer.byteLength < 16 || dv.getUint32(0, true) !== CAP_MAGIC) return null;
  const version = dv.getUint32(8, true), count = dv.getUint32(12, true);
  let offset = 16;
  const caps = [];
  for (let k = 0; k < count; k++) {
    const plane = dv.getUint32(offset, true), cellsU = dv.getUint32(offset + 4, true), cellsV = dv.getUint32(offset + 8, true);
    const C = dv.getUint32(offset + 12, true), N = dv.getUint32(offset + 16, true);
    const f = new Float32Array(buffer, offset + 20, 9);
    offset += 56;
    const corners = new Uint16Array(buffer, offset, C * 2); offset += C * 4;
    const skinIndex = new Uint16Array(buffer, offset, C * 4); offset += C * 8;
    const skinWeight = new Uint8Array(buffer, offset, C * 4); offset += C * 4;
    const cells = new Uint32Array(buffer, offset, N); offset += N * 4;
    const cellStructure = new Uint16Array(buffer, offset, N); offset += N * 2 + (N % 2) * 2;
    caps.push({ plane, cellsU, cellsV, origin: f.slice(0, 3), axisU: f.slice(3, 6), axisV: f.slice(6, 9),
                corners, skinIndex, skinWeight, cells, cellStructure });
  }
  return { version, caps };
}

export class Clipping {
  /**
   * @param {object} o scene; list (HTMLElement for the plane rows); structures (Structures);
   *   sendView(); model() -> current model ({version, skeleton, surface, ...} or null)
   */
  constructor({ scene, list, structures, sendView, model }) {
    this.scene = scene;
    this.list = list;
    this.structures = structures;
    this.sendViewNow = sendView;
    this.model = model;
    this.planes = [];            // {point (rest), normal (rest, unit), anchor (material point), handle}
    this.uniforms = clipUniforms();
    this.caps = [];              // cap meshes on the scene
    this.capsReceived = 0;
    this._viewTimer = null;
    this._viewSent = 0;
    this.handleMaterial = new THREE.MeshBasicMaterial({ color: 0x7affb0, depthTest: false, transparent: true, opacity: 0.85 });
    this.handleGeometry = new THREE.TorusGeometry(1, 0.28, 8, 24);
  }

  /** Add rest-frame clipping to a surface material (all planes). */
  clipMaterial(material) {
    material.onBeforeCompile = (shader) => injectRestClip(shader, this.uniforms);
    material.customProgramCacheKey = () => 'rest-clip';
    return material;
  }

  /** [[nx, ny, nz, c], ...]: the planes as the view message carries them (kept: n . x + c >= 0). */
  viewPlanes() {
    return this.planes.map((p) => [p.normal.x, p.normal.y, p.normal.z, -p.normal.dot(p.point)]);
  }

  /** Whether a rest point is kept by every plane. */
  keeps(x, y, z) {
    for (const p of this.planes) {
      if (p.normal.x * x + p.normal.y * y + p.normal.z * z - p.normal.dot(p.point) < 0) return false;
    }
    return true;
  }

  /** For Surface.raycast: whether the rest point at weights (wa, wb, wc) of vertices a, b, c is kept. */
  keepRest(rest) {
    if (this.planes.length === 0) return null;
    return (a, b, c, wa, wb, wc) => this.keeps(
      wa * rest[3 * a] + wb * rest[3 * b] + wc * rest[3 * c],
      wa * rest[3 * a + 1] + wb * rest[3 * b + 1] + wc * rest[3 * c + 1],
      wa * rest[3 * a + 2] + wb * rest[3 * b + 2] + wc * rest[3 * c + 2]);
  }

  /** A new plane through rest point `point` with unit `normal` (kept side); false when full or not finite. */
  add(point, normal, anchor = null, size = 0.005) {
    if (this.planes.length >= MAX_PLANES) return false;
    const values = [point.x, point.y, point.z, normal.x, normal.y, normal.z];
    if (!values.every(Number.isFinite) || normal.lengthSq() < 1e-18) {
      console.warn('clip: a plane needs a finite point and normal');
      return false;
    }
    const handle = new THREE.Mesh(this.handleGeometry, this.handleMaterial);
    handle.renderOrder = 4;
    handle.scale.setScalar(size);
    this.scene.add(handle);
    this.planes.push({ point: point.clone(), normal: normal.clone().normalize(), anchor, handle });
    this.changed(true);
    return true;
  }

  /** Move plane `index` by `distance` metres along its normal. */
  move(index, distance) {
    const plane = this.planes[index];
    if (!plane || !Number.isFinite(distance)) return;
    plane.point.addScaledVector(plane.normal, distance);
    this.changed(false);
  }

  remove(index) {
    const [plane] = this.planes.splice(index, 1);
    if (plane) this.scene.remove(plane.handle);
    this.changed(true);
  }

  clear() {
    for (const plane of this.planes) this.scene.remove(plane.handle);
    this.planes = [];
    this.changed(true);
  }

  changed(now) {
    const u = this.uniforms;
    u.uRestClipCount.value = this.planes.length;
    this.planes.forEach((p, i) => u.uRestClip.value[i].set(p.normal.x, p.normal.y, p.normal.z, -p.normal.dot(p.point)));
    for (const cap of this.caps) this.clipCap(cap);
    if (this.planes.length === 0) this.dropCaps();
    this.renderList();
    this.sendView(now);
  }

  /** Send the view message now, or (while dragging) at most every VIEW_PERIOD_MS with the last state. */
  sendView(now = true) {
    const since = performance.now() - this._viewSent;
    if (now || since >= VIEW_PERIOD_MS) {
      clearTimeout(this._viewTimer);
      this._viewTimer = null;
      this._viewSent = performance.now();
      this.sendViewNow();
    } else if (!this._viewTimer) {
      this._viewTimer = setTimeout(() => { this._viewTimer = null; this.sendView(true); }, VIEW_PERIOD_MS - since);
    }
  }

  /** Index of the plane whose handle is within `radius` px of (x, y), or -1. */
  handleAt(x, y, project, radius) {
    let best = -1, bestD = radius;
    this.planes.forEach((plane, i) => {
      const s = project(plane.handle.position);
      const d = Math.hypot(s.x - x, s.y - y);
      if (d < bestD) { best = i; bestD = d; }
    });
    return best;
  }

  /** Each frame: handles where their material point is now (plus how far the plane was moved). */
  update(surface) {
    const anchorAt = new THREE.Vector3(), restAt = new THREE.Vector3();
    for (const plane of this.planes) {
      if (plane.anchor && surface) {
        surface.point(plane.anchor, anchorAt);
        surface.restPoint(plane.anchor, restAt);
        plane.handle.position.copy(anchorAt).addScaledVector(plane.normal, plane.normal.dot(plane.point) - plane.normal.dot(restAt));
      } else plane.handle.position.copy(plane.point);
      plane.handle.lookAt(plane.handle.position.clone().add(plane.normal));
    }
  }

  // -- caps ----------------------------------------------------------------------------------
  dropCaps() {
    for (const cap of this.caps) {
      this.scene.remove(cap);
      cap.geometry.dispose(); cap.material.map.dispose(); cap.material.dispose();
    }
    this.caps = [];
  }

  /** A cap frame from the bridge: replace the caps. */
  applyCaps(parsed) {
    const model = this.model();
    if (!model || parsed.version !== model.version) return;
    this.dropCaps();
    this.capsReceived++;
    if (this.planes.length === 0) return;
    for (const cap of parsed.caps) {
      if (cap.cells.length === 0 || cap.plane >= this.planes.length) continue;
      const mesh = this.capMesh(cap, model);
      this.caps.push(mesh);
      this.scene.add(mesh);
    }
  }

  capMesh(cap, model) {
    const C = cap.corners.length / 2, stride = cap.cellsU + 1;
    const positions = new Float32Array(C * 3), uv = new Float32Array(C * 2);
    const lookup = new Int32Array(stride * (cap.cellsV + 1)).fill(-1);
    for (let k = 0; k < C; k++) {
      const i = cap.corners[2 * k], j = cap.corners[2 * k + 1];
      for (let a = 0; a < 3; a++) positions[3 * k + a] = cap.origin[a] + i * cap.axisU[a] + j * cap.axisV[a];
      uv[2 * k] = i / cap.cellsU; uv[2 * k + 1] = j / cap.cellsV;
      lookup[j * stride + i] = k;
    }
    const index = new Uint32Array(cap.cells.length * 6);
    cap.cells.forEach((cell, n) => {
      const i = cell % cap.cellsU, j = (cell - i) / cap.cellsU;
      const a = lookup[j * stride + i], b = lookup[j * stride + i + 1];
      const c = lookup[(j + 1) * stride + i], d = lookup[(j + 1) * stride + i + 1];
      index.set([a, b, d, a, d, c], 6 * n);
    });
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
    geometry.setAttribute('uv', new THREE.BufferAttribute(uv, 2));
    geometry.setAttribute('skinIndex', new THREE.Uint16BufferAttribute(cap.skinIndex, 4));
    geometry.setAttribute('skinWeight', new THREE.BufferAttribute(cap.skinWeight, 4, true));
    geometry.setIndex(new THREE.BufferAttribute(index, 1));
    const texels = new Uint8Array(cap.cellsU * cap.cellsV * 4);
    const map = new THREE.DataTexture(texels, cap.cellsU, cap.cellsV);
    map.magFilter = map.minFilter = THREE.NearestFilter;
    map.colorSpace = THREE.SRGBColorSpace; // the structure colours as given, like the surface's
    const material = new THREE.MeshBasicMaterial({ map, alphaTest: 0.5, side: THREE.DoubleSide });
    const uniforms = clipUniforms();
    material.onBeforeCompile = (shader) => injectRestClip(shader, uniforms);
    material.customProgramCacheKey = () => 'rest-clip';
    const mesh = new THREE.SkinnedMesh(geometry, material);
    mesh.bind(model.skeleton, new THREE.Matrix4());
    mesh.frustumCulled = false;
    mesh.userData = { cap, uniforms };
    this.colourCap(mesh);
    this.clipCap(mesh);
    return mesh;
  }

  /** A cap is clipped by the other planes (its own would cut it in half along itself). */
  clipCap(mesh) {
    const { cap, uniforms } = mesh.userData;
    const others = this.planes.filter((_, i) => i !== cap.plane);
    uniforms.uRestClipCount.value = others.length;
    others.forEach((p, i) => uniforms.uRestClip.value[i].set(p.normal.x, p.normal.y, p.normal.z, -p.normal.dot(p.point)));
  }

  colourCap(mesh) {
    const { cap } = mesh.userData;
    const texels = mesh.material.map.image.data;
    texels.fill(0);
    const table = this.structures.table;
    for (let n = 0; n < cap.cells.length; n++) {
      const row = cap.cellStructure[n];
      if (row >= table.length || !this.structures.visibleRow(row)) continue;
      const color = table[row].color, at = 4 * cap.cells[n];
      texels[at] = color[0] * CAP_SHADE; texels[at + 1] = color[1] * CAP_SHADE; texels[at + 2] = color[2] * CAP_SHADE;
      texels[at + 3] = 255;
    }
    mesh.material.map.needsUpdate = true;
  }

  /** Structures shown or hidden: recolour the caps. */
  recolour() { for (const cap of this.caps) this.colourCap(cap); }

  /** Cells drawn in the caps (what the tests read). */
  capCells() {
    return this.caps.map((mesh) => {
      const { cap } = mesh.userData;
      let shown = 0;
      for (let n = 0; n < cap.cells.length; n++) if (this.structures.visibleRow(cap.cellStructure[n])) shown++;
      return { plane: cap.plane, cells: cap.cells.length, shown };
    });
  }

  renderList() {
    this.list.replaceChildren();
    this.planes.forEach((plane, i) => {
      const row = document.createElement('div');
      row.className = 'plane';
      const label = document.createElement('span');
      const n = plane.normal;
      label.textContent = `plane ${i + 1}  n = (${n.x.toFixed(2)}, ${n.y.toFixed(2)}, ${n.z.toFixed(2)})`;
      const remove = document.createElement('button');
      remove.textContent = '×';
      remove.title = 'remove this clip plane';
      remove.addEventListener('click', () => this.remove(i));
      row.append(label, remove);
      this.list.append(row);
    });
  }
}
