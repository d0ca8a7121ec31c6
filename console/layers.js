// Canvas layers for Leaflet that stay fast with 100,000 defects: points are projected once
// (to zoom-0 pixels) and every redraw scales them, batching one path per style. A click
// picks the nearest point within a few pixels.

import { COA } from './ui.js';

/* global L */

const DPR = () => window.devicePixelRatio || 1;

/**
 * Places `canvas` over the map's container at the screen's density and clears it; returns
 * its context (in CSS pixels) and the container's size.
 */
function fitCanvas(canvas, map) {
  const size = map.getSize();
  const dpr = DPR();
  L.DomUtil.setPosition(canvas, map.containerPointToLayerPoint([0, 0]));
  canvas.width = Math.round(size.x * dpr);
  canvas.height = Math.round(size.y * dpr);
  canvas.style.width = `${size.x}px`;
  canvas.style.height = `${size.y}px`;
  const ctx = canvas.getContext('2d');
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, size.x, size.y);
  return { ctx, size };
}

/** A defect's radius in pixels at `zoom`: larger as the map zooms in. */
function pointRadius(zoom) {
  return Math.max(3, Math.min(8, 2 + zoom - 14));
}

/** A canvas sized to the map, redrawn after every move or zoom. */
const CanvasLayer = L.Layer.extend({
  onAdd(map) {
    this._map = map;
    this._canvas = L.DomUtil.create('canvas', 'pv-canvas leaflet-zoom-hide');
    map.getPanes().overlayPane.appendChild(this._canvas);
    map.on('moveend zoomend resize viewreset', this._reset, this);
    this._reset();
  },

  onRemove(map) {
    this._canvas.remove();
    map.off('moveend zoomend resize viewreset', this._reset, this);
  },

  /** Redraws at the next frame: a fit or a zoom fires several events, one draw serves all. */
  _reset() {
    if (this._frame) return;
    this._frame = requestAnimationFrame(() => {
      this._frame = null;
      if (this._map) this._redraw();
    });
  },

  _redraw() {
    const map = this._map;
    const { ctx, size } = fitCanvas(this._canvas, map);
    // The global pixel of the container's corner at this zoom.
    const corner = map.containerPointToLayerPoint([0, 0]).add(map.getPixelOrigin());
    this._draw(ctx, Math.pow(2, map.getZoom()), corner, size);
    for (const done of this._waiting || []) done();
    this._waiting = [];
  },

  /** Resolves once the layer has drawn what it holds now. */
  drawn() {
    return new Promise((resolve) => {
      (this._waiting = this._waiting || []).push(resolve);
      this._reset();
    });
  },
});

function project(map, lat, lon) {
  const p = map.options.crs.latLngToPoint(L.latLng(lat, lon), 0);
  return [p.x, p.y];
}

/** Module footprints, outlined in grey (filled when too small to outline). */
export const ModuleLayer = CanvasLayer.extend({
  initialize(rings) {
    this._rings = rings; // [[lat, lon, lat, lon, …], …]
  },

  onAdd(map) {
    this._xy = this._rings.map((r) => {
      const out = new Float64Array(r.length);
      for (let i = 0; i < r.length; i += 2) {
        const [x, y] = project(map, r[i], r[i + 1]);
        out[i] = x;
        out[i + 1] = y;
      }
      return out;
    });
    CanvasLayer.prototype.onAdd.call(this, map);
  },

  _draw(ctx, scale, corner, size) {
    ctx.fillStyle = '#e9ecef';
    ctx.strokeStyle = '#868e96';
    ctx.lineWidth = 0.75;
    // Paths of a thousand footprints at most: one path of a whole plant's modules costs
    // far more to fill than its parts (as the points did).
    const flush = () => {
      ctx.fill();
      ctx.stroke();
      ctx.beginPath();
    };
    ctx.beginPath();
    let inPath = 0;
    for (const r of this._xy) {
      const x0 = r[0] * scale - corner.x;
      const y0 = r[1] * scale - corner.y;
      if (x0 < -200 || y0 < -200 || x0 > size.x + 200 || y0 > size.y + 200) continue;
      ctx.moveTo(x0, y0);
      for (let i = 2; i < r.length; i += 2) ctx.lineTo(r[i] * scale - corner.x, r[i + 1] * scale - corner.y);
      ctx.closePath();
      if (++inPath === 1000) {
        flush();
        inPath = 0;
      }
    }
    if (inPath) flush();
  },
});

/**
 * Defects as points: coloured and shaped by CoA (CoA 3 drawn last, on top), `transient`
 * ones faded, the selected one ringed.
 */
export const DefectLayer = CanvasLayer.extend({
  /**
   * `opts.onPick(id)` hears of a click on a point. `opts.styles`, when given, draws each
   * point by the style its `style` column names (`[{colour, shape}]`, drawn in that order,
   * the last on top) instead of by CoA.
   */
  initialize(opts = {}) {
    this._onPick = opts.onPick;
    this._styles = opts.styles || null;
    this._points = null;
    this._selected = null;
  },

  /**
   * Sets the points: `{ids, lat, lon, coa, transient}` columns (arrays of one length), or
   * with `styles`, `{ids, lat, lon, style}`.
   */
  setPoints(points) {
    this._points = points;
    if (this._map) {
      this._projectAll();
      this._reset();
    }
  },

  /** Rings the defect `id` (or none), on a canvas of its own: the points stay as drawn. */
  select(id) {
    this._selected = id;
    if (this._map) this._ring();
  },

  _ring() {
    const { ctx } = fitCanvas(this._ringCanvas, this._map);
    const p = this._points;
    const i = p && this._selected !== null ? p.ids.indexOf(this._selected) : -1;
    if (i < 0 || !this._sx) return;
    const r = pointRadius(this._map.getZoom());
    ctx.beginPath();
    ctx.arc(this._sx[i], this._sy[i], r + 6, 0, 2 * Math.PI);
    ctx.strokeStyle = '#000';
    ctx.lineWidth = 3;
    ctx.stroke();
  },

  onAdd(map) {
    map.on('click', this._click, this);
    if (this._points) this._projectAll();
    CanvasLayer.prototype.onAdd.call(this, map);
    this._ringCanvas = L.DomUtil.create('canvas', 'pv-canvas leaflet-zoom-hide');
    map.getPanes().overlayPane.appendChild(this._ringCanvas);
  },

  onRemove(map) {
    map.off('click', this._click, this);
    this._ringCanvas.remove();
    CanvasLayer.prototype.onRemove.call(this, map);
  },

  _projectAll() {
    const p = this._points;
    const n = p.ids.length;
    this._x = new Float64Array(n);
    this._y = new Float64Array(n);
    for (let i = 0; i < n; i++) {
      const [x, y] = project(this._map, p.lat[i], p.lon[i]);
      this._x[i] = x;
      this._y[i] = y;
    }
    this._sx = new Float32Array(n);
    this._sy = new Float32Array(n);
  },

  _draw(ctx, scale, corner, size) {
    const p = this._points;
    if (!p) return;
    const n = p.ids.length;
    const r = pointRadius(this._map.getZoom());
    // One pass: screen positions, and the visible points by style (faded first, then CoA
    // 1, 2, 3: CoA 3 ends on top).
    const styles = this._styles;
    const groups = Array.from({ length: styles ? styles.length : 8 }, () => []);
    let visible = 0;
    for (let i = 0; i < n; i++) {
      const x = this._x[i] * scale - corner.x;
      const y = this._y[i] * scale - corner.y;
      this._sx[i] = x;
      this._sy[i] = y;
      if (x < -r || y < -r || x > size.x + r || y > size.y + r) continue;
      groups[styles ? p.style[i] : (p.transient[i] ? 0 : 4) + p.coa[i]].push(i);
      visible++;
    }
    // Each style's shape is drawn once into a sprite and stamped at every point: 100,000
    // points cost a few tens of milliseconds (one path of 100,000 shapes costs seconds).
    for (let g = 0; g < groups.length; g++) {
      const idx = groups[g];
      if (!idx.length) continue;
      const sprite = styles ? spriteOf(styles[g], false, r) : spriteOf(COA[g % 4] || COA[1], g < 4, r);
      const half = sprite.size / 2;
      for (const i of idx) ctx.drawImage(sprite.canvas, this._sx[i] - half, this._sy[i] - half, sprite.size, sprite.size);
    }
    this._visible = visible;
    this._ring();
  },

  _click(e) {
    const p = this._points;
    if (!p || !this._onPick) return;
    const at = e.containerPoint;
    let best = -1;
    let bestD = 12 * 12;
    for (let i = 0; i < p.ids.length; i++) {
      const dx = this._sx[i] - at.x;
      const dy = this._sy[i] - at.y;
      const d = dx * dx + dy * dy;
      if (d < bestD) { bestD = d; best = i; }
    }
    if (best >= 0) this._onPick(p.ids[best]);
  },
});

const sprites = new Map();

/** A style's shape (`{colour, shape}`, faded or not) of radius `r`, outlined, on a small canvas at the screen's density. */
function spriteOf(style, faded, r) {
  const dpr = DPR();
  const key = `${style.colour}/${style.shape}/${faded}/${r}/${dpr}`;
  let s = sprites.get(key);
  if (s) return s;
  const size = Math.ceil(2 * r * 1.3 + 4);
  const canvas = document.createElement('canvas');
  canvas.width = Math.ceil(size * dpr);
  canvas.height = Math.ceil(size * dpr);
  const ctx = canvas.getContext('2d');
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.beginPath();
  shape(ctx, style.shape, size / 2, size / 2, r);
  ctx.globalAlpha = faded ? 0.3 : 1;
  ctx.fillStyle = style.colour;
  ctx.fill();
  ctx.strokeStyle = '#111';
  ctx.lineWidth = 1;
  ctx.stroke();
  s = { canvas, size };
  sprites.set(key, s);
  return s;
}

function shape(ctx, kind, x, y, r) {
  if (kind === 'square') {
    ctx.moveTo(x - r, y - r);
    ctx.rect(x - r, y - r, 2 * r, 2 * r);
  } else if (kind === 'triangle') {
    const h = r * 1.25;
    ctx.moveTo(x, y - h);
    ctx.lineTo(x + h, y + h * 0.8);
    ctx.lineTo(x - h, y + h * 0.8);
    ctx.closePath();
  } else {
    ctx.moveTo(x + r, y);
    ctx.arc(x, y, r, 0, 2 * Math.PI);
  }
}
