// The coordinator's map: draws the GeoJSON the ground service sends (the same features the exports write)
// and the vehicles, live from /api/stream; buttons run the console's actions with the same questions.
"use strict";

const params = new URLSearchParams(location.search);
const QS = params.get("token") ? "?token=" + encodeURIComponent(params.get("token")) : "";
const map = L.map("map", { zoomSnap: 0.25 });
map.setView([0, 0], 2);
L.control.scale({ metric: true, imperial: false, position: "bottomleft", maxWidth: 160 }).addTo(map);

const North = L.Control.extend({
  onAdd() {
    const d = L.DomUtil.create("div", "north");
    d.innerHTML = "&#9650;<br>N";
    d.title = "north is up";
    return d;
  },
});
new North({ position: "topright" }).addTo(map);

const features = L.layerGroup().addTo(map);
const vehicles = L.layerGroup().addTo(map);
const gridLayer = L.layerGroup().addTo(map);
let basemap = null;
let fitted = false;
let lastFix = null;  // the newest fix, for the "zoom to fix" button
let updates = 0;

const COLORS = {
  center: "#333", stop: "#1f6fd1", planned: "#1f6fd1", flown: "#0a0", geofence: "#888",
  wedge: "#ff8c00", fix: "#d00", ellipse: "#d00", operator: "#6a0dad", emitter: "#999", search_area: "#2a2", suggested_site: "#e80",
};

// an area as people on foot read it: m² below a hectare, else hectares (the console's ``area_text``)
const areaText = m2 => m2 >= 1e4 ? (m2 / 1e4).toFixed(2) + " ha" : Math.round(m2) + " m²";

function pathStyle(p) {
  const k = p.kind;
  // the style applies to points too (Leaflet restyles every layer with it), so the classes live here
  const cls = "aoa-" + k + (p.reached ? " aoa-reached" : "") + (p.team ? " aoa-team-" + p.team : "");
  const s = { className: cls, color: COLORS[k] || "#000", weight: 2 };
  if (k === "wedge") Object.assign(s, { fillOpacity: 0.25, weight: 1.5, dashArray: p.ambiguous ? "4 4" : null });
  if (k === "ellipse") Object.assign(s, { fillOpacity: 0.2, weight: 2 });
  if (k === "geofence") Object.assign(s, { fill: false, weight: 1, dashArray: "6 6" });
  if (k === "planned") Object.assign(s, { weight: 1, dashArray: "3 5", opacity: 0.7 });
  if (k === "flown") Object.assign(s, { weight: 2.5 });
  if (k === "search_area") Object.assign(s, { fillOpacity: p.level < 0.9 ? 0.25 : 0.1, weight: 1, dashArray: p.level < 0.9 ? null : "5 4" });
  return s;
}

function pointLayer(f, ll) {
  const p = f.properties;
  const base = { className: "aoa-" + p.kind, color: COLORS[p.kind] || "#000", weight: 2, fillOpacity: 0.9 };
  if (p.kind === "fix") {
    return L.circleMarker(ll, Object.assign(base, { radius: 7, fillColor: "#f33" }))
      .bindTooltip(`fix ±${p.semi_major_m.toFixed(1)} × ${p.semi_minor_m.toFixed(1)} m (95 %)`,
        { permanent: true, direction: "right", className: "vlabel" });
  }
  if (p.kind === "stop") {
    return L.circleMarker(ll, Object.assign(base, {
      radius: 3, fillColor: p.reached ? "#1f6fd1" : "#fff",
    })).bindTooltip(`${p.team}/${p.vehicle} stop ${p.stop}${p.reached ? " (reached)" : ""}`);
  }
  if (p.kind === "operator") {
    return L.circleMarker(ll, Object.assign(base, { radius: 6, fillColor: "#6a0dad" })).bindTooltip("you");
  }
  if (p.kind === "suggested_site") {  // a suggestion: a hollow orange ring, said as one in its label
    return L.circleMarker(ll, Object.assign(base, { radius: 9, color: "#e80", weight: 3, fillOpacity: 0 }))
      .bindTooltip(`next team ${p.rank}? ${p.crossing_deg.toFixed(0)}° crossing, 95 % area → ${areaText(p.expected_area_m2)}`,
        { permanent: true, direction: "left", className: "vlabel" });
  }
  if (p.kind === "center") {
    return L.circleMarker(ll, Object.assign(base, { radius: 4, fillColor: "#333" })).bindTooltip(`${p.team} CR`);
  }
  return L.circleMarker(ll, Object.assign(base, { radius: 4, fillOpacity: 0.3 })).bindTooltip(p.kind);
}

// --- a plain metric grid when there is no offline basemap -------------------------------------------------
function niceStep(m) {
  const e = Math.pow(10, Math.floor(Math.log10(m)));
  for (const f of [1, 2, 5, 10]) if (f * e >= m) return f * e;
  return 10 * e;
}

function drawGrid() {
  gridLayer.clearLayers();
  if (basemap) return;
  const b = map.getBounds();
  const c = map.getCenter();
  const mLat = 111195, mLon = 111195 * Math.cos(c.lat * Math.PI / 180);
  const widthM = (b.getEast() - b.getWest()) * mLon;
  const step = niceStep(widthM / 8);
  const lat0 = Math.floor(b.getSouth() * mLat / step) * step, lat1 = b.getNorth() * mLat;
  const lon0 = Math.floor(b.getWest() * mLon / step) * step, lon1 = b.getEast() * mLon;
  const opts = { className: "aoa-grid", interactive: false, color: "#bbb", weight: 1 };
  for (let y = lat0; y <= lat1 + step; y += step) {
    gridLayer.addLayer(L.polyline([[y / mLat, b.getWest()], [y / mLat, b.getEast()]], opts));
  }
  for (let x = lon0; x <= lon1 + step; x += step) {
    gridLayer.addLayer(L.polyline([[b.getSouth(), x / mLon], [b.getNorth(), x / mLon]], opts));
  }
  document.getElementById("gridstep").textContent = `grid ${step >= 1000 ? step / 1000 + " km" : step + " m"}`;
}

const GridLabel = L.Control.extend({
  onAdd() {
    const d = L.DomUtil.create("div", "north");
    d.id = "gridstep";
    d.style.fontSize = "11px";
    return d;
  },
});

// --- the panel ------------------------------------------------------------------------------------------
function text(id, s) { document.getElementById(id).textContent = s; }

function row(cells) {
  const tr = document.createElement("tr");
  for (const c of cells) {
    const td = document.createElement("td");
    if (c instanceof Node) td.appendChild(c); else td.textContent = c;
    tr.appendChild(td);
  }
  return tr;
}

// an ambiguous bearing is said in full; the fusion's notes (e.g. the spherical model was used) as ⚠ N,
// their text on hover, so the table stays readable
function notes(t) {
  if (t.ambiguous) return badge(`⚠ AMBIGUOUS: ${t.bearing_deg.toFixed(1)}° or ${t.mirror_bearing_deg == null ? "its mirror" : t.mirror_bearing_deg.toFixed(1) + "°"}`, "error");
  if (!t.warnings.length) return "";
  const b = badge(`⚠ ${t.warnings.length}`, "warning");
  b.title = t.warnings.join("\n");
  return b;
}

function badge(s, cls) { const b = document.createElement("span"); b.textContent = s; b.className = cls; return b; }

function panel(st) {
  text("scenario", `${st.scenario} · op ${st.op}`);
  const fix = st.estimate && st.estimate.fix;
  const fd = document.getElementById("fix");
  const zoom = document.getElementById("zoom-fix");
  zoom.disabled = !fix;
  lastFix = fix || null;
  if (fix) {
    const e = fix.ellipse;
    fd.textContent = `${fix.lat_deg.toFixed(6)}, ${fix.lon_deg.toFixed(6)}  ±${e.semi_major_m.toFixed(1)} × ${e.semi_minor_m.toFixed(1)} m (95 %)`;
    if (fix.warnings.length) fd.textContent += "  ⚠ " + fix.warnings.join("; ");
    fd.className = fix.warnings.length ? "warning" : "has";
  } else { fd.textContent = "no fix yet"; fd.className = ""; }
  const teams = document.querySelector("#teams tbody");
  teams.replaceChildren(...(st.estimate ? st.estimate.teams : []).map(t => t.status === "estimate"
    ? row([t.team, `${t.bearing_deg.toFixed(2)}° ± ${t.std_deg.toFixed(2)}°`, `${t.stops_used.length} stops`,
      notes(t)])
    : row([t.team, "waiting for reports", "", ""])));
  const vt = document.querySelector("#vehicles tbody");
  vt.replaceChildren(...st.vehicles.map(v => row([
    `${v.team}/${v.vehicle}`,
    v.link === "ok" ? badge(`${v.silent_s.toFixed(1)}s`, "ok") : badge(v.link === "lost" ? `LOST ${Math.round(v.silent_s)}s` : "none", "bad"),
    v.mode + (v.armed ? " ⚡" : ""),
    v.alt_m === null ? "–" : v.alt_m.toFixed(0),
    v.role === "explorer" ? `${v.stop}/${v.stops}` : (v.stop ? "hov" : "–"),
    v.agent === "ok" ? badge("ok", "ok") : badge(v.agent, "bad"),
    v.armed ? badge("armed", "warning") : (v.landed ? "landed" : "on ground"),
  ])));
  const ev = document.getElementById("events");
  ev.replaceChildren(...st.events.map(e => { const li = document.createElement("li"); li.textContent = `${e.level === "info" ? "note" : e.level}: ${e.text}`; li.className = e.level + (e.withdrawn ? " withdrawn" : ""); return li; }));
  ev.scrollTop = ev.scrollHeight;
  const ns = document.getElementById("next-site");  // a suggestion the operator accepts or dismisses
  ns.textContent = st.next_site ? st.next_site.text + (st.next_site.accepted ? " (accepted)" : "") : "no suggestion now";
  ns.className = st.next_site ? "has" : "";
  const acts = document.getElementById("actions"), siteActs = document.getElementById("site-actions");
  const button = a => {
    const b = document.createElement("button");
    b.textContent = a.label; b.id = "act-" + a.name;
    b.onclick = () => act(a);
    return b;
  };
  const fleetActs = st.actions.filter(a => a.panel !== "next_site"), nextActs = st.actions.filter(a => a.panel === "next_site");
  if (st.read_only) acts.textContent = st.command_post ? "command post: each team's ground station flies its vehicles" : "read-only: attached to another ground station";
  else if (acts.childElementCount !== fleetActs.length) acts.replaceChildren(...fleetActs.map(button));
  if (siteActs.childElementCount !== nextActs.length) siteActs.replaceChildren(...nextActs.map(button));
  for (const b of acts.querySelectorAll("button")) b.disabled = st.busy;
  for (const b of siteActs.querySelectorAll("button")) b.disabled = st.busy || !st.next_site;
}

async function act(a) {
  if (a.question && !window.confirm(a.question)) return;
  try {
    const r = await fetch(`/api/action/${a.name}${QS}`, {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ confirm: !!a.question }),
    });
    const j = await r.json();
    if (!r.ok || !j.ok) alert(`${a.label}: ${j.error || "failed"}`);
  } catch (e) { alert(`${a.label}: ${e}`); }
}

// --- live state -----------------------------------------------------------------------------------------
function draw(st) {
  if (st.tiles && !basemap) {
    basemap = L.tileLayer(`/tiles/{z}/{x}/{y}${QS}`, { minZoom: st.tiles.min_zoom, maxNativeZoom: st.tiles.max_zoom, maxZoom: 22 }).addTo(map);
  } else if (!st.tiles && !map.hasLayer(gridLayer)) gridLayer.addTo(map);
  features.clearLayers();
  const gj = L.geoJSON(st.map, {
    style: f => pathStyle(f.properties), pointToLayer: pointLayer,
    onEachFeature: (f, layer) => {  // the search area says its level and size
      const p = f.properties;
      if (p.kind === "search_area") layer.bindTooltip(`search area ${Math.round(p.level * 100)} %: ${areaText(p.area_m2)}`);
    },
  }).addTo(features);
  vehicles.clearLayers();
  for (const v of st.vehicles) {
    if (v.lat_deg === null) continue;
    const color = v.link === "ok" ? "#0a0" : v.link === "lost" ? "#d00" : "#888";
    L.circleMarker([v.lat_deg, v.lon_deg], { radius: 5, color, fillColor: color, fillOpacity: 1, className: "aoa-vehicle" })
      .bindTooltip(`${v.team}/${v.vehicle} ${v.mode} ${v.role === "explorer" ? v.stop + "/" + v.stops : ""}`,
        { className: "vlabel", permanent: true, direction: "top" })
      .addTo(vehicles);
  }
  if (!fitted && gj.getLayers().length) {
    map.fitBounds(gj.getBounds(), { padding: [20, 20] });
    fitted = true;
  }
  panel(st);
  document.body.dataset.updates = String(++updates);
}

document.getElementById("zoom-fix").onclick = () => {  // the fix and its 95 % ellipse, filling the map
  if (!lastFix) return;
  const r = Math.max(lastFix.ellipse.semi_major_m, 5) * 3;
  const dlat = r / 111195, dlon = dlat / Math.cos(lastFix.lat_deg * Math.PI / 180);
  map.fitBounds([[lastFix.lat_deg - dlat, lastFix.lon_deg - dlon], [lastFix.lat_deg + dlat, lastFix.lon_deg + dlon]]);
  fitted = true;
};

new GridLabel({ position: "bottomright" }).addTo(map);
map.on("moveend zoomend", drawGrid);

const conn = document.getElementById("conn");
const es = new EventSource(`/api/stream${QS}`);
es.onopen = () => { conn.textContent = "live"; conn.className = "ok"; };
es.onerror = () => { conn.textContent = "connection lost: retrying"; conn.className = "bad"; };
es.onmessage = m => draw(JSON.parse(m.data));
