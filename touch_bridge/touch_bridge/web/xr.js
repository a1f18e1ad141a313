// VR: the heart at arm's length in a WebXR headset; a controller's trigger pulls, its grip pins,
// the thumbstick turns and scales the view.
//
// three's WebXRManager poses the camera relative to its parent, so the camera and the
// controllers hang under a rig whose transform maps the headset's local-floor space (+Y up,
// -Z ahead) into the model frame (+Z up): everything else -- picks, clip planes, touches --
// stays in the model frame.  A controller's touch goes to the bridge as the page's touches do,
// with the camera the bridge ray-casts from placed at the controller, looking along its ray,
// the touch at the centre pixel: the bridge begins it where the ray meets the deformed surface
// and keeps the grabbed point at that distance along the ray as the controller moves (the
// paper's constant-depth rule, with the controller for the screen).  When the session ends --
// the headset taken off -- held touches are cancelled and the page goes back to the screen.

import * as THREE from 'three';

const ARM = new THREE.Vector3(0, 1.35, -0.55); // where the heart's centre sits in local-floor space [m]
const HELD_SIZE = 0.3;                         // the heart's diameter as it first appears in the headset [m]
const RAY_FOV = 10;                            // the controller camera's field of view [deg] (the centre pixel is used)
const RAY_PX = 64;
const TURN_RATE = 1.5;                         // rad/s at full thumbstick
const SCALE_RATE = 1.0;                        // e-folds/s at full thumbstick
const DEAD_ZONE = 0.15;

export class XR {
  /**
   * @param {object} o renderer, scene, camera, button (HTMLElement), target() -> Vector3 (the heart's centre),
   *   size() -> the heart's radius [m],
   *   pickRay(origin, dir) -> hit or null, send(message), newTouchId(), nearestOwnPin(point) -> id or null,
   *   markTouch(id, point, pinned), onExit()
   */
  constructor(o) {
    Object.assign(this, o);
    this.rig = new THREE.Group();
    this.scene.add(this.rig);
    this.rig.add(this.camera);
    this.session = null;
    this.supported = false;
    this.scale = 1;         // model metres per headset metre
    this.yaw = 0;
    this.held = new Map();  // controller index -> {id, pin}
    this.stats = { sessions: 0, ended: 0, touches: 0, moves: 0, pins: 0, cancelled: 0 };
    this.controllers = [0, 1].map((index) => {
      const controller = this.renderer.xr.getController(index);
      controller.userData.index = index;
      controller.addEventListener('connected', (event) => { controller.userData.source = event.data; });
      controller.addEventListener('disconnected', () => { controller.userData.source = null; this.release(index, 'cancel'); });
      controller.addEventListener('selectstart', () => this.grab(index));
      controller.addEventListener('selectend', () => this.release(index, 'up'));
      controller.addEventListener('squeezestart', () => this.squeeze(index));
      const ray = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3(0, 0, -0.6)]),
        new THREE.LineBasicMaterial({ color: 0x7afcff }));
      controller.add(ray);
      this.rig.add(controller);
      return controller;
    });
    this.renderer.xr.enabled = true;
    this.button.addEventListener('click', () => (this.session ? this.exit() : this.enter()));
    if (navigator.xr && navigator.xr.addEventListener) navigator.xr.addEventListener('devicechange', () => this.refresh());
    this.refresh();
  }

  /** Show "Enter VR" when the browser offers an immersive VR session. */
  async refresh() {
    let supported = false;
    try { supported = !!navigator.xr && await navigator.xr.isSessionSupported('immersive-vr'); } catch { supported = false; }
    this.supported = supported;
    this.button.hidden = !supported;
    return supported;
  }

  async enter() {
    if (this.session || !navigator.xr) return false;
    const session = await navigator.xr.requestSession('immersive-vr', { optionalFeatures: ['local-floor'] });
    this.renderer.xr.setReferenceSpaceType('local-floor');
    // the screen's depth range is fitted to its orbit; the headset's is the room's (restored on exit)
    this.camera.near = 0.02;
    this.camera.far = 50;
    this.camera.updateProjectionMatrix();
    await this.renderer.xr.setSession(session);
    this.session = session;
    this.stats.sessions++;
    session.addEventListener('end', () => this.ended());
    this.scale = 2 * this.size() / HELD_SIZE; // model metres per headset metre: a held-sized heart
    this.yaw = 0;
    this.place();
    this.button.textContent = 'Exit VR';
    return true;
  }

  exit() { if (this.session) return this.session.end(); return Promise.resolve(); }

  /** The session is over (asked for, or the headset taken off): cancel what is held, back to the screen. */
  ended() {
    for (const index of [...this.held.keys()]) this.release(index, 'cancel');
    this.session = null;
    this.stats.ended++;
    this.rig.matrix.identity();
    this.rig.position.set(0, 0, 0); this.rig.quaternion.identity(); this.rig.scale.set(1, 1, 1);
    this.rig.updateMatrixWorld(true);
    this.button.textContent = 'Enter VR';
    this.onExit();
  }

  get presenting() { return !!this.session; }

  /** The rig: local-floor -> model frame, the heart's centre at ARM, turned by yaw, scaled. */
  place() {
    const upright = new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(1, 0, 0), Math.PI / 2); // +Y -> +Z
    const turn = new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(0, 0, 1), this.yaw);
    const rotation = turn.multiply(upright);
    const centre = this.target();
    // model = centre + scale * R (xr - ARM)
    this.rig.quaternion.copy(rotation);
    this.rig.scale.setScalar(this.scale);
    this.rig.position.copy(centre).sub(ARM.clone().applyQuaternion(rotation).multiplyScalar(this.scale));
    this.rig.updateMatrixWorld(true);
  }

  /** A controller's ray in the model frame: {origin, direction, quaternion}. */
  ray(index) {
    const controller = this.controllers[index];
    controller.updateMatrixWorld(true);
    const origin = new THREE.Vector3(), quaternion = new THREE.Quaternion(), scale = new THREE.Vector3();
    controller.matrixWorld.decompose(origin, quaternion, scale);
    return { origin, quaternion, direction: new THREE.Vector3(0, 0, -1).applyQuaternion(quaternion) };
  }

  /** The camera the bridge casts from: at the controller, looking along its ray; the touch at its centre pixel. */
  cameraOf(ray) {
    const q = ray.quaternion;
    return { p: ray.origin.toArray(), q: [q.x, q.y, q.z, q.w], fov: RAY_FOV, w: RAY_PX, h: RAY_PX };
  }

  grab(index) {
    if (this.held.has(index)) return;
    const ray = this.ray(index);
    const hit = this.pickRay(ray.origin, ray.direction);
    if (!hit) return;
    const id = this.newTouchId(`xr${index}`);
    this.held.set(index, { id, pin: false, last: ray });
    this.send({ type: 'touch', phase: 'down', id, x: RAY_PX / 2, y: RAY_PX / 2, camera: this.cameraOf(ray) });
    this.markTouch(id, hit.point, false);
    this.stats.touches++;
  }

  squeeze(index) {
    const touch = this.held.get(index);
    if (touch) { touch.pin = true; return; } // pinned where the trigger lets go
    const ray = this.ray(index);
    const hit = this.pickRay(ray.origin, ray.direction);
    const pin = hit ? this.nearestOwnPin(hit.point) : null;
    if (pin) this.send({ type: 'unpin', id: pin });
  }

  release(index, phase) {
    const touch = this.held.get(index);
    if (!touch) return;
    this.held.delete(index);
    if (touch.pin && phase === 'up') {
      this.send({ type: 'pin', id: touch.id });
      this.stats.pins++;
    }
    this.send({ type: 'touch', phase, id: touch.id });
    if (phase === 'cancel') this.stats.cancelled++;
  }

  /** Each XR frame: held touches follow their controllers; the thumbstick turns and scales. */
  update(seconds) {
    if (!this.session) return;
    for (const [index, touch] of this.held) {
      const ray = this.ray(index);
      if (ray.origin.distanceTo(touch.last.origin) < 1e-5 && ray.quaternion.angleTo(touch.last.quaternion) < 1e-4) continue;
      touch.last = ray;
      this.send({ type: 'touch', phase: 'move', id: touch.id, x: RAY_PX / 2, y: RAY_PX / 2, camera: this.cameraOf(ray) });
      this.stats.moves++;
    }
    let turned = false;
    for (const controller of this.controllers) {
      const gamepad = controller.userData.source && controller.userData.source.gamepad;
      if (!gamepad || !gamepad.axes) continue;
      const axes = gamepad.axes.length >= 4 ? [gamepad.axes[2], gamepad.axes[3]] : [gamepad.axes[0], gamepad.axes[1]];
      if (Math.abs(axes[0]) > DEAD_ZONE) { this.yaw -= axes[0] * TURN_RATE * seconds; turned = true; }
      if (Math.abs(axes[1]) > DEAD_ZONE) {
        this.scale = THREE.MathUtils.clamp(this.scale * Math.exp(axes[1] * SCALE_RATE * seconds), 0.05, 20);
        turned = true;
      }
    }
    if (turned) this.place();
  }

  state() {
    return { supported: this.supported, presenting: this.presenting, scale: this.scale, yaw: this.yaw,
             held: this.held.size, ...this.stats };
  }
}
