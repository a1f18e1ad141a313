// Measurements: two taps on the deformed surface, the distance in mm, live as the heart deforms.
//
// Each end is a material point -- the hit triangle's three vertices and the hit's barycentric
// weights -- so the segment stays on the tissue it was placed on and its length follows the
// deformation (Surface.point skins the three vertices each frame).  The list is kept per page
// and per model version in localStorage (a cut makes a new version, whose vertices differ).
// Entries read back from storage are checked: indices in range, weights finite, or the entry is
// dropped with a console line.

import * as THREE from 'three';

const STORAGE_PREFIX = 'palpate.measurements.';
export const MAX_MEASUREMENTS = 32;

function validPoint(point, V) {
  if (!point || typeof point !== 'object') return false;
  for (const key of ['a', 'b', 'c']) if (!Number.isInteger(point[key]) || point[key] < 0 || point[key] >= V) return false;
  const weights = [point.u, point.v, point.w];
  if (!weights.every((w) => typeof w === 'number' && Number.isFinite(w) && w >= -1e-3 && w <= 1 + 1e-3)) return false;
  return Math.abs(point.u + point.v + point.w - 1) < 1e-3;
}

export class Measurements {
  /**
   * @param {object} o scene; list (HTMLElement); labels (HTMLElement for the on-screen lengths);
   *   project(Vector3) -> {x, y}; storage (localStorage or null)
   */
  constructor({ scene, list, labels, project, storage }) {
    this.scene = scene;
    this.list = list;
    this.labelBox = labels;
    this.project = project;
    this.storage = storage;
    this.items = [];         // {a, b, line, ends, label, mm}
    this.pending = null;     // the first point of a measurement being placed
    this.version = null;
    this.V = 0;
    this.refused = 0;
    this.lineMaterial = new THREE.LineBasicMaterial({ color: 0x7afcff, depthTest: false });
    this.endMaterial = new THREE.MeshBasicMaterial({ color: 0x7afcff, depthTest: false });
    this.endGeometry = new THREE.SphereGeometry(1, 12, 8);
    this.size = 0.002;
  }

  /** A new model: drop the old segments, read this version's list back. */
  setModel(version, V, size) {
    this.clearScene();
    this.version = version;
    this.V = V;
    this.size = size;
    this.pending = null;
    for (const entry of this.load()) this.add(entry.a, entry.b, { save: false });
    this.renderList();
  }

  key() { return `${STORAGE_PREFIX}${this.version}`; }

  load() {
    if (!this.storage || this.version === null) return [];
    let entries;
    try { entries = JSON.parse(this.storage.getItem(this.key()) || '[]'); } catch { entries = null; }
    if (!Array.isArray(entries)) { console.warn('measure: stored list is not a list; ignored'); return []; }
    const good = entries.filter((e) => e && validPoint(e.a, this.V) && validPoint(e.b, this.V));
    if (good.length !== entries.length) {
      this.refused += entries.length - good.length;
      console.warn(`measure: ${entries.length - good.length} stored measurement(s) refused (bad numbers)`);
    }
    return good.slice(0, MAX_MEASUREMENTS);
  }

  save() {
    if (!this.storage || this.version === null) return;
    try {
      this.storage.setItem(this.key(), JSON.stringify(this.items.map(({ a, b }) => ({ a, b }))));
    } catch (error) { console.warn('measure: cannot save:', error.message); }
  }

  /** A tap on the surface at material point `point` (or null: a miss). Returns the new item when it completes one. */
  tap(point) {
    if (!point) return null;
    if (!this.pending) { this.pending = point; this.renderList(); return null; }
    const a = this.pending;
    this.pending = null;
    return this.add(a, point);
  }

  /** Add a measurement between two material points; null (and a console line) when they are bad. */
  add(a, b, { save = true } = {}) {
    const clean = (p) => ({ a: p.a, b: p.b, c: p.c, u: p.u, v: p.v, w: p.w });
    if (!validPoint(a, this.V) || !validPoint(b, this.V)) {
      this.refused++;
      console.warn('measure: a measurement needs two points on the surface (vertex indices and finite weights)');
      return null;
    }
    if (this.items.length >= MAX_MEASUREMENTS) { console.warn(`measure: at most ${MAX_MEASUREMENTS}`); return null; }
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(6), 3));
    const line = new THREE.Line(geometry, this.lineMaterial);
    line.renderOrder = 5;
    line.frustumCulled = false;
    const ends = [0, 1].map(() => {
      const end = new THREE.Mesh(this.endGeometry, this.endMaterial);
      end.renderOrder = 5;
      end.scale.setScalar(this.size);
      return end;
    });
    const label = document.createElement('div');
    label.className = 'measure-label';
    this.labelBox.append(label);
    const item = { a: clean(a), b: clean(b), line, ends, label, mm: NaN };
    this.scene.add(line, ...ends);
    this.items.push(item);
    if (save) this.save();
    this.renderList();
    return item;
  }

  remove(index) {
    const [item] = this.items.splice(index, 1);
    if (item) this.dropItem(item);
    this.save();
    this.renderList();
  }

  clear() {
    this.clearScene();
    this.pending = null;
    this.save();
    this.renderList();
  }

  clearScene() {
    for (const item of this.items) this.dropItem(item);
    this.items = [];
  }

  dropItem(item) {
    this.scene.remove(item.line, ...item.ends);
    item.line.geometry.dispose();
    item.label.remove();
  }

  /** Each frame: ends where their material is now, the length in mm, the label on screen. */
  update(surface, visible = true) {
    if (!surface) return;
    const p = new THREE.Vector3(), q = new THREE.Vector3();
    this.items.forEach((item, i) => {
      surface.point(item.a, p);
      surface.point(item.b, q);
      const positions = item.line.geometry.attributes.position;
      positions.setXYZ(0, p.x, p.y, p.z);
      positions.setXYZ(1, q.x, q.y, q.z);
      positions.needsUpdate = true;
      item.ends[0].position.copy(p);
      item.ends[1].position.copy(q);
      item.mm = 1000 * p.distanceTo(q);
      const text = `${item.mm.toFixed(1)} mm`;
      const at = this.project(p.clone().add(q).multiplyScalar(0.5));
      item.label.hidden = !visible;
      if (item.label.textContent !== text) item.label.textContent = text;
      if (item.listText && item.listText.textContent !== `${i + 1}: ${text}`) item.listText.textContent = `${i + 1}: ${text}`;
      item.label.style.transform = `translate(${at.x.toFixed(0)}px, ${at.y.toFixed(0)}px)`;
    });
  }

  lengths() { return this.items.map((item) => item.mm); }

  renderList() {
    this.list.replaceChildren();
    this.items.forEach((item, i) => {
      const row = document.createElement('div');
      row.className = 'measurement';
      const text = document.createElement('span');
      text.textContent = `${i + 1}: ${Number.isFinite(item.mm) ? item.mm.toFixed(1) : '…'} mm`;
      item.listText = text;
      const remove = document.createElement('button');
      remove.textContent = '×';
      remove.title = 'remove this measurement';
      remove.addEventListener('click', () => this.remove(i));
      row.append(text, remove);
      this.list.append(row);
    });
    if (this.pending) {
      const hint = document.createElement('div');
      hint.className = 'hint';
      hint.textContent = 'tap the second point';
      this.list.append(hint);
    }
  }
}
