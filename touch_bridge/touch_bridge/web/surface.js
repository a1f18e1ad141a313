// The deformed surface on the CPU: the GPU's skinning formula, a ray cast, and plane sections.
//
// The GPU skins the mesh for drawing; the page needs the same deformed positions for its own
// picks, for measurements that follow the tissue and for the mesh's outline on image slices.
// v = sum_j w_j (R(q_j) (v0 - x0_j) + x_j): the sim's linear blend skinning with k = 4, as
// three's SkinnedMesh computes it with one bone per particle (bind matrix = translation by -x0).
// Skinning every vertex of the 28 k-vertex CT heart takes a few ms, so it is done at most once
// per pose frame (cached by the pose serial), and only when something asks.

export class Surface {
  constructor({ restVertices, faces, skinIndex, skinWeight, restParticles }) {
    this.rest = restVertices;       // Float32Array V*3
    this.faces = faces;             // Uint32Array F*3
    this.skinIndex = skinIndex;     // Uint16Array V*4
    this.skinWeight = skinWeight;   // Float32Array V*4
    this.restParticles = restParticles;
    this.V = restVertices.length / 3;
    this.F = faces.length / 3;
    this.positions = null;          // latest particle poses (null: rest)
    this.orientations = null;
    this.serial = 0;
    this._skinned = null;
    this._skinnedSerial = -1;
  }

  setPose(positions, orientations) {
    this.positions = positions;
    this.orientations = orientations;
    this.serial++;
  }

  /** Deformed position of vertex v into out[offset..offset+2]. */
  vertex(v, out, offset = 0) {
    const rest = this.rest, x0 = this.restParticles, pos = this.positions, rot = this.orientations;
    let ox = 0, oy = 0, oz = 0;
    const vx = rest[3 * v], vy = rest[3 * v + 1], vz = rest[3 * v + 2];
    if (!pos) { out[offset] = vx; out[offset + 1] = vy; out[offset + 2] = vz; return out; }
    for (let k = 0; k < 4; k++) {
      const w = this.skinWeight[4 * v + k];
      if (w === 0) continue;
      const j = this.skinIndex[4 * v + k];
      const dx = vx - x0[3 * j], dy = vy - x0[3 * j + 1], dz = vz - x0[3 * j + 2];
      const qx = rot[4 * j], qy = rot[4 * j + 1], qz = rot[4 * j + 2], qw = rot[4 * j + 3];
      // t = 2 q x d; d' = d + w t + q x t
      const tx = 2 * (qy * dz - qz * dy), ty = 2 * (qz * dx - qx * dz), tz = 2 * (qx * dy - qy * dx);
      ox += w * (dx + qw * tx + (qy * tz - qz * ty) + pos[3 * j]);
      oy += w * (dy + qw * ty + (qz * tx - qx * tz) + pos[3 * j + 1]);
      oz += w * (dz + qw * tz + (qx * ty - qy * tx) + pos[3 * j + 2]);
    }
    out[offset] = ox; out[offset + 1] = oy; out[offset + 2] = oz;
    return out;
  }

  /** Float32Array V*3 of every deformed vertex (cached per pose frame). */
  all() {
    if (this._skinnedSerial !== this.serial) {
      if (!this._skinned) this._skinned = new Float32Array(this.V * 3);
      for (let v = 0; v < this.V; v++) this.vertex(v, this._skinned, 3 * v);
      this._skinnedSerial = this.serial;
    }
    return this._skinned;
  }

  /** Deformed position of a material point {a, b, c, u, v, w} (vertices, barycentric weights). */
  point(anchor, out) {
    const p = this._tmp || (this._tmp = new Float32Array(3));
    let x = 0, y = 0, z = 0;
    for (const [vertex, weight] of [[anchor.a, anchor.u], [anchor.b, anchor.v], [anchor.c, anchor.w]]) {
      this.vertex(vertex, p);
      x += weight * p[0]; y += weight * p[1]; z += weight * p[2];
    }
    return out.set(x, y, z);
  }

  /** Rest position of a material point into a Vector3-like {x, y, z} (set()). */
  restPoint(anchor, out) {
    const r = this.rest;
    const at = (axis) => anchor.u * r[3 * anchor.a + axis] + anchor.v * r[3 * anchor.b + axis] + anchor.w * r[3 * anchor.c + axis];
    return out.set(at(0), at(1), at(2));
  }

  /**
   * First hit of the ray origin + t dir (t > 0) on the deformed surface (Moller-Trumbore, both
   * sides), skipping faces where keepFace(f) is false and hits whose rest point keepRest(a, b, c,
   * wa, wb, wc) refuses (wa, wb, wc: the barycentric weights of a, b, c).  Returns {t, face, a, b, c, u, v, w} (u, v, w: the weights of a, b, c) or null.
   */
  raycast(origin, dir, keepFace = null, keepRest = null) {
    const p = this.all(), f = this.faces;
    const ox = origin.x, oy = origin.y, oz = origin.z, dx = dir.x, dy = dir.y, dz = dir.z;
    let best = Infinity, hit = null;
    for (let i = 0; i < this.F; i++) {
      if (keepFace && !keepFace(i)) continue;
      const a = f[3 * i], b = f[3 * i + 1], c = f[3 * i + 2];
      const ax = p[3 * a], ay = p[3 * a + 1], az = p[3 * a + 2];
      const e1x = p[3 * b] - ax, e1y = p[3 * b + 1] - ay, e1z = p[3 * b + 2] - az;
      const e2x = p[3 * c] - ax, e2y = p[3 * c + 1] - ay, e2z = p[3 * c + 2] - az;
      const px = dy * e2z - dz * e2y, py = dz * e2x - dx * e2z, pz = dx * e2y - dy * e2x;
      const det = e1x * px + e1y * py + e1z * pz;
      if (Math.abs(det) < 1e-30) continue;
      const inv = 1 / det;
      const tx = ox - ax, ty = oy - ay, tz = oz - az;
      const u = (tx * px + ty * py + tz * pz) * inv;
      if (u < 0 || u > 1) continue;
      const qx = ty * e1z - tz * e1y, qy = tz * e1x - tx * e1z, qz = tx * e1y - ty * e1x;
      const v = (dx * qx + dy * qy + dz * qz) * inv;
      if (v < 0 || u + v > 1) continue;
      const t = (e2x * qx + e2y * qy + e2z * qz) * inv;
      if (!(t > 0 && t < best)) continue;
      if (keepRest && !keepRest(a, b, c, 1 - u - v, u, v)) continue;
      best = t;
      hit = { t, face: i, a, b, c, u: 1 - u - v, v: u, w: v };
    }
    return hit;
  }

  /**
   * Segments where the deformed surface crosses the plane n . x = d: a Float32Array of
   * [x0, y0, z0, x1, y1, z1, ...] and the face of each segment.  keepFace as for raycast.
   */
  section(n, d, keepFace = null) {
    const p = this.all(), f = this.faces;
    const side = new Float32Array(this.V);
    for (let v = 0; v < this.V; v++) side[v] = n.x * p[3 * v] + n.y * p[3 * v + 1] + n.z * p[3 * v + 2] - d;
    const out = [], faces = [];
    const corner = [0, 0, 0];
    for (let i = 0; i < this.F; i++) {
      if (keepFace && !keepFace(i)) continue;
      corner[0] = f[3 * i]; corner[1] = f[3 * i + 1]; corner[2] = f[3 * i + 2];
      let crossings = 0;
      for (let e = 0; e < 3; e++) {
        const a = corner[e], b = corner[(e + 1) % 3];
        const sa = side[a], sb = side[b];
        if ((sa < 0) === (sb < 0)) continue;
        const t = sa / (sa - sb);
        out.push(p[3 * a] + t * (p[3 * b] - p[3 * a]), p[3 * a + 1] + t * (p[3 * b + 1] - p[3 * a + 1]),
          p[3 * a + 2] + t * (p[3 * b + 2] - p[3 * a + 2]));
        crossings++;
      }
      if (crossings === 2) faces.push(i);
      else out.length -= 3 * crossings; // a vertex exactly on the plane: no segment
    }
    return { points: new Float32Array(out), faces };
  }
}
