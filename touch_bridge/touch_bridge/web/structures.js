// The model's structures (its label table): one mesh each, shown, hidden or see-through.
//
// The bridge sends a structures frame after each model frame (protocol.py, "PLPS"): the table
// {label, name, color} and each face's row in it (touch_bridge/structures.py decides which
// structure a face belongs to, for the page and the bridge's picks alike).  Until it comes, the
// whole surface is one structure.  What is hidden here cannot be touched: the page's pick skips
// it and the view message tells the bridge (page_views.py), whose own pick skips it too.

const MAGIC = 0x53504c50; // "PLPS" as little-endian u32

/** {version, table, faces (Uint16Array F)} of a structures frame, or null if it is not one. */
export function parseStructures(buffer) {
  const dv = new DataView(buffer);
  if (buffer.byteLength < 20 || dv.getUint32(0, true) !== MAGIC) return null;
  const version = dv.getUint32(8, true), F = dv.getUint32(12, true), tableBytes = dv.getUint32(16, true);
  const table = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 20, tableBytes)));
  const faces = new Uint16Array(buffer, 20 + tableBytes, F);
  return { version, table, faces };
}

export class Structures {
  /**
   * @param {HTMLElement} list   where the panel rows go
   * @param {() => void} onChange called after any visibility or opacity change
   */
  constructor(list, onChange) {
    this.list = list;
    this.onChange = onChange;
    this.table = [{ label: 0, name: 'surface', color: [196, 82, 74] }];
    this.faces = null;        // Uint16Array F: row of each face
    this.settings = new Map(); // label -> {visible, opacity}; kept across model versions
  }

  /** A new model (before its structures frame): one structure, every face in it. */
  reset(F) {
    this.table = [{ label: 0, name: 'surface', color: [196, 82, 74] }];
    this.faces = new Uint16Array(F);
    this.render();
  }

  /** The structures frame of the current model. */
  apply(parsed) {
    this.table = parsed.table;
    this.faces = parsed.faces;
    this.render();
  }

  setting(label) {
    let entry = this.settings.get(label);
    if (!entry) { entry = { visible: true, opacity: 1 }; this.settings.set(label, entry); }
    return entry;
  }

  visibleRow(row) { return row < this.table.length && this.setting(this.table[row].label).visible; }
  opacityOfRow(row) { return row < this.table.length ? this.setting(this.table[row].label).opacity : 1; }

  /** Whether face f may be touched (its structure is shown). */
  faceShown(f) { return this.visibleRow(this.faces[f]); }

  hiddenLabels() { return this.table.map((s) => s.label).filter((label) => !this.setting(label).visible); }
  anyHidden() { return this.hiddenLabels().length > 0; }

  /** Set a structure's visibility/opacity by label; false (and a console line) for an unknown label. */
  set(label, { visible, opacity } = {}) {
    if (!this.table.some((s) => s.label === label)) {
      console.warn(`structures: no structure ${label} in this model`);
      return false;
    }
    const entry = this.setting(label);
    if (visible !== undefined) entry.visible = !!visible;
    if (opacity !== undefined && Number.isFinite(opacity)) entry.opacity = Math.min(1, Math.max(0.05, opacity));
    this.render();
    this.onChange();
    return true;
  }

  /** Show only this structure ("only this one"). */
  only(label) {
    if (!this.table.some((s) => s.label === label)) return this.set(label);
    for (const s of this.table) this.setting(s.label).visible = s.label === label;
    this.render();
    this.onChange();
    return true;
  }

  showAll() {
    for (const s of this.table) this.setting(s.label).visible = true;
    this.render();
    this.onChange();
  }

  render() {
    const list = this.list;
    list.replaceChildren();
    for (const s of this.table) {
      const entry = this.setting(s.label);
      const row = document.createElement('div');
      row.className = 'structure';
      row.dataset.label = String(s.label);
      const show = document.createElement('input');
      show.type = 'checkbox';
      show.checked = entry.visible;
      show.title = 'show / hide';
      show.addEventListener('change', () => this.set(s.label, { visible: show.checked }));
      const swatch = document.createElement('span');
      swatch.className = 'swatch';
      swatch.style.background = `rgb(${s.color.join(',')})`;
      const name = document.createElement('span');
      name.className = 'name';
      name.textContent = s.name || `label ${s.label}`;
      const opacity = document.createElement('input');
      opacity.type = 'range'; opacity.min = '0.05'; opacity.max = '1'; opacity.step = '0.05';
      opacity.value = String(entry.opacity);
      opacity.title = 'opacity';
      opacity.addEventListener('input', () => this.set(s.label, { opacity: Number(opacity.value) }));
      const only = document.createElement('button');
      only.textContent = 'only';
      only.title = 'show only this structure';
      only.addEventListener('click', () => this.only(s.label));
      row.append(show, swatch, name, opacity, only);
      list.append(row);
    }
  }
}
