// The sim's anchors: where the body holds the heart (the bridge's `anchors` text frame,
// touch_bridge/protocol.py).  Each anchor is a set of particles the sim keeps at their rest
// positions, so the dots are drawn once and never move.  They are small slate dots drawn over the
// heart (the held particles lie inside the tissue) and take no touches: the page's picks cast on
// the surface only, so a finger on a dot grabs the surface under it.  The frame may come before
// the model it belongs to; the dots show with that model only.

import * as THREE from 'three';

const DOT_PX = 7;

/** A round dot (the points are squares otherwise): white disc on clear, alpha-tested. */
function discTexture(side = 32) {
  const texels = new Uint8Array(side * side * 4);
  for (let j = 0; j < side; j++) for (let i = 0; i < side; i++) {
    const inside = Math.hypot(i + 0.5 - side / 2, j + 0.5 - side / 2) <= side / 2 - 1;
    texels.set(inside ? [255, 255, 255, 255] : [0, 0, 0, 0], 4 * (j * side + i));
  }
  const texture = new THREE.DataTexture(texels, side, side);
  texture.needsUpdate = true;
  return texture;
}

function isPoint(p) {
  return Array.isArray(p) && p.length === 3 && p.every((v) => typeof v === 'number' && Number.isFinite(v));
}

/** Why an anchors message cannot be used, or null. */
export function anchorsProblem(message) {
  if (!Number.isInteger(message.version) || message.version <= 0) return 'bad version';
  if (!Array.isArray(message.anchors)) return 'no anchors list';
  for (const anchor of message.anchors) {
    if (typeof anchor !== 'object' || anchor === null || typeof anchor.id !== 'string') return 'an anchor without an id';
    if (!Array.isArray(anchor.points) || !anchor.points.length || !anchor.points.every(isPoint)) {
      return `anchor ${anchor.id}: bad points`;
    }
  }
  return null;
}

export class AnchorDots {
  /** @param {object} o scene */
  constructor({ scene }) {
    this.scene = scene;
    this.message = null;   // the latest valid anchors message
    this.version = null;   // the page's model version
    this.dots = null;      // THREE.Points of the shown anchors
    this.problem = '';
    this.material = new THREE.PointsMaterial({ color: 0x8c99ad, size: DOT_PX, sizeAttenuation: false,
                                               depthTest: false, map: discTexture(), alphaTest: 0.5 });
  }

  onMessage(message) {
    const problem = anchorsProblem(message);
    if (problem) { this.problem = problem; console.warn(`anchors: ${problem}; not shown`); return; }
    this.problem = '';
    this.message = message;
    if (Array.isArray(message.colour) && message.colour.length === 3) {
      this.material.color.setRGB(...message.colour.map((c) => c / 255), THREE.SRGBColorSpace);
    }
    this.show();
  }

  /** The page's model changed: show the anchors that belong to it. */
  setModel(version) {
    this.version = version;
    this.show();
  }

  show() {
    if (this.dots) { this.scene.remove(this.dots); this.dots.geometry.dispose(); this.dots = null; }
    const anchors = this.shown();
    if (!anchors.length) return;
    const flat = new Float32Array(anchors.reduce((n, a) => n + a.points.length, 0) * 3);
    let n = 0;
    for (const anchor of anchors) for (const p of anchor.points) { flat.set(p, n); n += 3; }
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(flat, 3));
    this.dots = new THREE.Points(geometry, this.material);
    this.dots.frustumCulled = false;
    this.dots.renderOrder = 4;
    this.scene.add(this.dots);
  }

  /** The anchors of the page's model ([] when the bridge has sent none for it). */
  shown() {
    return this.message && this.message.version === this.version ? this.message.anchors : [];
  }

  state() {
    return {
      version: this.message ? this.message.version : null, problem: this.problem, drawn: !!this.dots,
      anchors: this.shown().map((a) => ({ id: a.id, why: a.why, points: a.points })),
    };
  }
}
