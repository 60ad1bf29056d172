/*
 * Furnace wall viewer: the unrolled difference map of a furnace, streamed as tiles by
 * `furnace serve` (pipeline/server/app.py), with Leaflet's CRS.Simple.
 *
 * Tile scheme (pipeline/server/tiles.py): tiles are 256 x 256. Zoom 0 is the whole map in one
 * tile (the coarsest pyramid level L); zoom z shows level L - z; zoom L is full resolution.
 * Tile (x, y) covers columns [256x, 256x + 256) of the zoom's extent (theta from 0 at the left)
 * and rows counted from its top (the highest z), so y = 0 is the top band. The extent of zoom z
 * is the coarsest level's size doubled z times; the level's lowest row sits on its bottom edge.
 *
 * Map units are pixels of zoom 0: lng = u (column), lat = -v (v = row from the top). So at every
 * zoom:   theta_rad = lng * unit_theta_rad      z_m = z_top_m + lat * unit_z_m
 * with unit_* and z_top_m from the furnace record (GET furnaces -> maps[method].tiles).
 *
 * Parameters in the URL hash: #f=<furnace>&m=<method>&v=<vmax metres>; #token=<bearer token>
 * is moved to sessionStorage and removed from the address bar.
 */
(function () {
  "use strict";

  const $ = (id) => document.getElementById(id);
  const state = {
    furnaces: [],        // records from GET furnaces
    furnace: null,       // the current record
    method: null,
    vmax: 0.05,
    geo: null,           // the current map's tiles block plus extents
    token: sessionStorage.getItem("furnace-token") || null,
    tilesLoaded: 0,
    tileErrors: 0,
  };

  // ------------------------------------------------------------------ small helpers
  function esc(s) {
    return String(s).replace(/[&<>"']/g, (c) => ({
      "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;",
    }[c]));
  }
  function fmt(x, digits) { return Number(x).toFixed(digits); }
  function signed(x, digits) { return (x > 0 ? "+" : x < 0 ? "\u2212" : "") + fmt(Math.abs(x), digits); }
  function signedShort(x) {  // at most one decimal, none when whole: +2.5, -5, 0
    const r = Math.round(Math.abs(x) * 10) / 10;
    return (x > 0 ? "+" : x < 0 ? "\u2212" : "") + String(r);
  }
  function cm(m, digits) { return signed(m * 100, digits === undefined ? 1 : digits) + " cm"; }
  function status(text) { $("status").textContent = text; }
  function headers() { return state.token ? { Authorization: "Bearer " + state.token } : {}; }

  async function getJSON(url) {
    const r = await fetch(url, { headers: headers() });
    if (r.status === 401) { const e = new Error("unauthorised"); e.status = 401; throw e; }
    if (!r.ok) { const e = new Error(url + ": HTTP " + r.status); e.status = r.status; throw e; }
    return r.json();
  }
  function apiBase(fid, method) {
    return "furnaces/" + encodeURIComponent(fid) + "/" + encodeURIComponent(method);
  }

  function readHash() {
    const p = new URLSearchParams(location.hash.replace(/^#/, ""));
    if (p.get("token")) {
      state.token = p.get("token");
      sessionStorage.setItem("furnace-token", state.token);
      p.delete("token");
      history.replaceState(null, "", location.pathname + location.search + (p.toString() ? "#" + p : ""));
    }
    return { f: p.get("f"), m: p.get("m"), v: parseFloat(p.get("v")) };
  }
  function writeHash() {
    const p = new URLSearchParams();
    if (state.furnace) p.set("f", state.furnace.id);
    if (state.method) p.set("m", state.method);
    p.set("v", String(state.vmax));
    history.replaceState(null, "", "#" + p);
  }

  // ------------------------------------------------------------------ coordinates
  function thetaOf(lng) { return lng * state.geo.unit_theta_rad; }
  function zOf(lat) { return state.geo.z_top_m + lat * state.geo.unit_z_m; }
  function lngOf(theta) { return theta / state.geo.unit_theta_rad; }
  function latOf(z) { return (z - state.geo.z_top_m) / state.geo.unit_z_m; }
  function radius() { return state.furnace && state.furnace.frame ? state.furnace.frame.radius_m : null; }

  // ------------------------------------------------------------------ the map
  const map = L.map("map", {
    // integer zooms only: at fractional zooms Chromium leaves hairline seams between scaled tiles
    crs: L.CRS.Simple, minZoom: -3, zoomSnap: 1, zoomDelta: 1, preferCanvas: true,
    attributionControl: true, zoomControl: true,
  });
  map.attributionControl.setPrefix('<a href="https://leafletjs.com" title="Leaflet map library">Leaflet</a>');

  // tiles fetched with the bearer token when there is one (an <img src> cannot send it)
  const FurnaceTiles = L.TileLayer.extend({
    createTile: function (coords, done) {
      if (!state.token) return L.TileLayer.prototype.createTile.call(this, coords, done);
      const img = document.createElement("img");
      img.alt = "";
      img.setAttribute("role", "presentation");
      fetch(this.getTileUrl(coords), { headers: headers() })
        .then((r) => { if (!r.ok) throw new Error("HTTP " + r.status); return r.blob(); })
        .then((blob) => {
          const url = URL.createObjectURL(blob);
          img.onload = () => { URL.revokeObjectURL(url); done(null, img); };
          img.onerror = () => { URL.revokeObjectURL(url); done(new Error("bad tile"), img); };
          img.src = url;
        })
        .catch((e) => done(e, img));
      return img;
    },
  });

  let tiles = null;
  let regionLayer = L.featureGroup();
  let marker = null;

  function tileUrl() {
    return apiBase(state.furnace.id, state.method) + "/tiles/{z}/{x}/{y}.png?vmax=" + state.vmax;
  }

  function showMap(keepView) {
    const rec = state.furnace.maps[state.method];
    const t = rec.tiles;
    state.geo = Object.assign({}, t, {
      z_min_m: rec.z_min_m, z_max_m: rec.z_max_m, theta_max_rad: rec.theta_max_rad,
    });
    const extent = L.latLngBounds([[-t.zoom0_rows, 0], [0, t.zoom0_cols]]);
    const data = L.latLngBounds([[latOf(rec.z_min_m), 0], [latOf(rec.z_max_m), lngOf(rec.theta_max_rad)]]);
    if (tiles) map.removeLayer(tiles);
    state.tilesLoaded = 0; state.tileErrors = 0;
    tiles = new FurnaceTiles(tileUrl(), {
      tileSize: t.size, minNativeZoom: 0, maxNativeZoom: t.max_zoom, maxZoom: t.max_zoom + 3,
      minZoom: -3, noWrap: true, bounds: extent, keepBuffer: 2, updateWhenZooming: false,
    });
    tiles.on("tileload", () => {
      state.tilesLoaded += 1;
      document.body.dataset.tilesLoaded = String(state.tilesLoaded);
    });
    tiles.on("tileerror", () => {
      state.tileErrors += 1;
      document.body.dataset.tileErrors = String(state.tileErrors);
    });
    // a change store's layer: its campaigns' dates, and what grey means
    const change = rec.layer === "change" && rec.change ?
      " \u00b7 " + (rec.change.dates || []).join(" to ") + " \u00b7 grey: no significant change" : "";
    tiles.on("load", () => status(state.furnace.id + " \u00b7 " + state.method + " \u00b7 " +
      rec.shape[0] + " \u00d7 " + rec.shape[1] + " px" + change));
    tiles.addTo(map);
    map.setMaxBounds(data.pad(0.5));
    map.setMaxZoom(t.max_zoom + 3);
    if (!keepView) map.fitBounds(data, { padding: [8, 8] });
    updateLegend();
    loadRegions();
    drawAxes();
    writeHash();
  }

  // ------------------------------------------------------------------ axes
  function niceStep(span, count) {
    const raw = span / Math.max(count, 1);
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 2.5, 5, 10]) if (raw <= m * p) return m * p;
    return 10 * p;
  }
  function decimals(step) { return Math.max(0, Math.ceil(-Math.log10(step) + 1e-9) + (step / Math.pow(10, Math.floor(Math.log10(step))) === 2.5 ? 1 : 0)); }

  function axisTicks(el, keepTitle, items, vertical) {
    el.querySelectorAll(".tick, .label").forEach((n) => n.remove());
    const size = map.getSize(), end = vertical ? size.y : size.x, margin = vertical ? 6 : 14;
    for (const it of items) {
      if (it.px < margin || it.px > end - margin) continue;  // a label cut by the edge
      const tick = document.createElement("div");
      tick.className = "tick";
      const label = document.createElement("div");
      label.className = "label";
      label.textContent = it.text;
      if (vertical) { tick.style.top = it.px + "px"; label.style.top = it.px + "px"; }
      else { tick.style.left = it.px + "px"; label.style.left = it.px + "px"; }
      el.insertBefore(label, keepTitle);
      el.insertBefore(tick, keepTitle);
    }
  }

  function drawAxes() {
    if (!state.geo) return;
    const size = map.getSize();
    const b = map.getBounds();
    const g = state.geo;
    // height
    const z0 = Math.max(zOf(b.getSouth()), g.z_min_m), z1 = Math.min(zOf(b.getNorth()), g.z_max_m);
    const ys = [];
    if (z1 > z0) {
      const step = niceStep(zOf(b.getNorth()) - zOf(b.getSouth()), size.y / 45);
      const d = decimals(step);
      for (let k = Math.ceil(z0 / step); k * step <= z1 + 1e-9; k++) {
        const z = k * step;
        ys.push({ px: map.latLngToContainerPoint([latOf(z), 0]).y, text: fmt(z, d) });
      }
    }
    axisTicks($("yaxis"), $("yaxis").querySelector(".axis-title"), ys, true);
    // around the wall: arc length at the mean radius, or degrees without one
    const R = radius();
    const th0 = Math.max(thetaOf(b.getWest()), 0), th1 = Math.min(thetaOf(b.getEast()), g.theta_max_rad);
    const xs = [];
    const toUnit = R ? (th) => th * R : (th) => th * 180 / Math.PI;
    const fromUnit = R ? (s) => s / R : (s) => s * Math.PI / 180;
    if (th1 > th0) {
      const span = toUnit(thetaOf(b.getEast()) - thetaOf(b.getWest()));
      const step = niceStep(span, size.x / 90);
      const d = decimals(step);
      for (let k = Math.ceil(toUnit(th0) / step); k * step <= toUnit(th1) + 1e-9; k++) {
        xs.push({ px: map.latLngToContainerPoint([0, lngOf(fromUnit(k * step))]).x, text: fmt(k * step, d) });
      }
    }
    axisTicks($("xaxis"), $("xaxis-title"), xs, false);
    $("xaxis-title").textContent = R
      ? "around the wall: arc length at R = " + fmt(R, 2) + " m (m), from \u03b8 = 0"
      : "around the wall: \u03b8 (degrees)";
  }
  map.on("move zoom resize viewreset", drawAxes);

  // ------------------------------------------------------------------ legend
  const Legend = L.Control.extend({
    options: { position: "bottomright" },
    onAdd: function () {
      const div = L.DomUtil.create("div", "panel legend");
      div.id = "legend";
      L.DomEvent.disableClickPropagation(div);
      return div;
    },
  });
  const legend = new Legend().addTo(map);
  function updateLegend() {
    const v = state.vmax;
    const div = legend.getContainer();
    const marks = [-v, -v / 2, 0, v / 2, v];
    // a change layer (a change store): the change since the baseline, grey where it is within
    // its level of detection (pipeline/server/tiles.py NOT_SIGNIFICANT_RGBA)
    const change = state.furnace && state.method &&
      (state.furnace.maps[state.method] || {}).layer === "change";
    div.innerHTML =
      '<div class="title">' + (change ? "Change since the baseline (cm)" : "Difference from the reference (cm)") + "</div>" +
      '<img class="bar" src="colormap.png" alt="colour bar">' +
      '<div class="ticks">' + marks.map((m) => "<span>" + esc(signedShort(m * 100)) + "</span>").join("") + "</div>" +
      (change ? '<div class="ends"><span class="s">\u25c0 towards the axis</span><span class="w">away (wear) \u25b6</span></div>' +
        '<div class="nodata"><i class="ns"></i>no significant change</div>' :
        '<div class="ends"><span class="s">\u25c0 scaffolding</span><span>healthy</span><span class="w">wearing \u25b6</span></div>') +
      '<div class="nodata"><i></i>not observed</div>';
    div.querySelectorAll(".ticks span").forEach((s, i) => { s.style.left = (i * 25) + "%"; });
  }

  // ------------------------------------------------------------------ value under a click
  const ValueBox = L.Control.extend({
    options: { position: "topright" },
    onAdd: function () {
      const div = L.DomUtil.create("div", "panel value");
      div.id = "value";
      div.innerHTML = '<div class="hint">Click the map for the value there.</div>';
      L.DomEvent.disableClickPropagation(div);
      return div;
    },
  });
  const valueBox = new ValueBox().addTo(map);

  function showValue(v, theta, z) {
    const div = valueBox.getContainer();
    const R = radius();
    const where = "\u03b8 " + fmt(theta * 180 / Math.PI, 1) + "\u00b0" +
      (R ? " (arc " + fmt(theta * R, 2) + " m)" : "") + " \u00b7 z " + fmt(z, 2) + " m";
    if (!v) {
      div.dataset.differenceM = "";
      div.innerHTML = '<div class="title">' + esc(where) + '</div><div class="hint">outside the map</div>';
      return;
    }
    if (v.difference_m === null) {
      div.dataset.differenceM = "nan";
      div.innerHTML = '<div class="title">' + esc(where) + '</div><div class="hint">not observed</div>';
      return;
    }
    const d = v.difference_m;
    div.dataset.row = String(v.row);
    div.dataset.col = String(v.col);
    const kind = d > 0.01 ? ["w", "wearing"] : d < -0.01 ? ["s", "scaffolding"] : ["h", "healthy"];
    div.dataset.differenceM = String(d);
    div.innerHTML = '<div class="title">' + esc(where) + "</div>" +
      '<div class="diff ' + kind[0] + '">' + esc(cm(d)) + "</div>" +
      '<div class="hint">' + (state.furnace.maps[state.method].layer === "change" ?
        "change since the baseline" : kind[1]) + " (" + esc(state.method) + ")</div>";
  }

  map.on("click", async (e) => {
    if (!state.geo) return;
    const theta = thetaOf(e.latlng.lng), z = zOf(e.latlng.lat);
    if (marker) marker.setLatLng(e.latlng); else marker = L.circleMarker(e.latlng, {
      radius: 6, color: "#111", weight: 2, fillColor: "#fff", fillOpacity: 0.6, interactive: false,
    }).addTo(map);
    if (theta < 0 || theta >= state.geo.theta_max_rad || z < state.geo.z_min_m || z >= state.geo.z_max_m) {
      showValue(null, theta, z);
      return;
    }
    const url = apiBase(state.furnace.id, state.method) + "/value?theta=" + theta + "&z=" + z;
    try { showValue(await getJSON(url), theta, z); }
    catch (err) { if (err.status === 404) showValue(null, theta, z); else status(String(err.message)); }
  });

  // ------------------------------------------------------------------ regions
  async function loadRegions() {
    regionLayer.clearLayers();
    const furnace = state.furnace, method = state.method;
    let data;
    try { data = await getJSON(apiBase(furnace.id, method) + "/regions"); }
    catch (err) { status("regions: " + err.message); return; }
    if (furnace !== state.furnace || method !== state.method) return;  // switched meanwhile
    for (const r of data.regions) {
      if (!r.bbox || r.bbox.length !== 4 || r.bbox.some((x) => x === null)) continue;
      const [t0, z0, t1, z1] = r.bbox;
      const spans = t1 >= t0 ? [[t0, t1]] : [[t0, state.geo.theta_max_rad], [0, t1]];  // wraps past 2 pi
      const colour = r.kind === "scaffolding" ? "#0028c8" : "#c00000";
      for (const [a, b] of spans) {
        const rect = L.rectangle([[latOf(z0), lngOf(a)], [latOf(z1), lngOf(b)]], {
          color: colour, weight: 2, fill: true, fillOpacity: 0.06, dashArray: r.kind === "scaffolding" ? "6 4" : null,
        });
        rect.bindTooltip(regionTip(r), { sticky: true, className: "region-tip" });
        regionLayer.addLayer(rect);
      }
    }
    document.body.dataset.regions = String(data.regions.length);
  }
  function regionTip(r) {
    const n = (x, d, unit) => (x === null || x === undefined ? "\u2013" : fmt(x, d) + unit);
    const depth = (x) => (x === null || x === undefined ? "\u2013" : fmt(Math.abs(x) * 100, 1) + " cm");
    return "<b>" + esc(r.kind === "scaffolding" ? "Scaffolding" : "Wearing") + " #" + esc(r.id) + "</b><br>" +
      "area " + n(r.area_m2, 3, " m\u00b2") + " \u00b7 volume " + n(r.volume_m3, 4, " m\u00b3") +
      (r.volume_m3 !== null && r.volume_m3 !== undefined ? " (" + fmt(r.volume_m3 * 1000, 1) + " L)" : "") + "<br>" +
      "depth mean " + depth(r.mean_depth_m) + ", max " + depth(r.max_depth_m) + "<br>" +
      "at \u03b8 " + n(r.centroid_theta_rad === null ? null : r.centroid_theta_rad * 180 / Math.PI, 1, "\u00b0") +
      ", z " + n(r.centroid_z_m, 2, " m");
  }
  $("show-regions").addEventListener("change", (e) => {
    if (e.target.checked) regionLayer.addTo(map); else map.removeLayer(regionLayer);
  });
  regionLayer.addTo(map);

  // ------------------------------------------------------------------ pickers
  function fillSelect(sel, values, current) {
    sel.replaceChildren(...values.map((v) => {
      const o = document.createElement("option");
      o.value = v; o.textContent = v; o.selected = v === current;
      return o;
    }));
  }
  function chooseFurnace(fid, method, keepView) {
    state.furnace = state.furnaces.find((f) => f.id === fid) || state.furnaces[0];
    const methods = state.furnace.methods;
    state.method = methods.includes(method) ? method : methods[0];
    fillSelect($("furnace"), state.furnaces.map((f) => f.id), state.furnace.id);
    fillSelect($("method"), methods, state.method);
    if (!state.method) { status(state.furnace.id + ": no maps yet"); return; }
    showMap(keepView);
  }
  $("furnace").addEventListener("change", (e) => chooseFurnace(e.target.value, state.method, false));
  $("method").addEventListener("change", (e) => {
    const old = state.furnace.maps[state.method], neu = state.furnace.maps[e.target.value];
    state.method = e.target.value;
    showMap(old && neu && old.shape.join() === neu.shape.join());
  });
  $("vmax").addEventListener("change", (e) => {
    state.vmax = parseFloat(e.target.value);
    if (tiles) tiles.setUrl(tileUrl());
    updateLegend();
    writeHash();
  });

  // ------------------------------------------------------------------ start
  function askToken(message) {
    $("token-dialog").hidden = false;
    $("token-error").textContent = message || "";
    $("token-input").focus();
  }
  $("token-ok").addEventListener("click", () => {
    state.token = $("token-input").value.trim() || null;
    if (state.token) sessionStorage.setItem("furnace-token", state.token);
    $("token-dialog").hidden = true;
    start();
  });
  $("token-input").addEventListener("keydown", (e) => { if (e.key === "Enter") $("token-ok").click(); });

  function applyVmax(v) {
    if (!(v > 0)) return;
    state.vmax = v;
    const opt = Array.from($("vmax").options).find((o) => parseFloat(o.value) === v);
    if (opt) opt.selected = true;
  }

  async function start() {
    const want = readHash();
    applyVmax(want.v);
    status("loading\u2026");
    try {
      state.furnaces = (await getJSON("furnaces")).furnaces;
    } catch (err) {
      if (err.status === 401) { askToken(state.token ? "That token was not accepted." : ""); return; }
      status("cannot list furnaces: " + err.message);
      return;
    }
    if (!state.furnaces.length) { status("no furnaces"); return; }
    chooseFurnace(want.f, want.m, false);
  }
  // a hash typed or linked while the page is open (our own updates use replaceState)
  window.addEventListener("hashchange", () => {
    const want = readHash();
    applyVmax(want.v);
    if (state.furnace) chooseFurnace(want.f || state.furnace.id, want.m || state.method, false);
  });
  start();

  // for scripts and tests: the map, the state and (theta, z) -> map position
  window.furnaceViewer = {
    map: map, state: state,
    latLngOf: (thetaRad, zM) => L.latLng(latOf(zM), lngOf(thetaRad)),
  };
})();
