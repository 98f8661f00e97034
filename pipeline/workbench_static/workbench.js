// filmtri measuring workbench: the scan as tiles, predictions and measurements of the ground points.
// Scan pixels: col to the right, row down, the centre of the top-left pixel at (0, 0) (docs/formats.md).
// The view: `scale` screen px per scan px, (cx, cy) the scan position at the viewport's centre.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const vp = $("viewport");
  const tilesEl = $("tiles");
  const svg = $("overlay");
  const SVGNS = "http://www.w3.org/2000/svg";
  const RESIDUAL_SCALE = 200;  // residual vectors drawn this many times their length
  const st = {
    overview: null, point: null, image: null, info: null, scale: 1, cx: 0, cy: 0, zoomSet: false,
    residuals: false, tiles: new Map(), drag: null, busy: false, cursor: null, focus: null,
  };

  // ------------------------------------------------------------------------------------ server
  async function api(path, body) {
    const opt = body === undefined ? {} :
      {method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)};
    const r = await fetch(path, opt);
    let d;
    try { d = await r.json(); } catch (e) { throw new Error(`${path}: HTTP ${r.status}`); }
    if (!r.ok) throw new Error(d.error || `HTTP ${r.status}`);
    return d;
  }
  const enc = encodeURIComponent;

  function say(text, kind) {
    const m = $("message");
    m.textContent = text || "";
    m.className = "message " + (kind || "");
  }
  const fmt = (v, d) => (v === null || v === undefined || !isFinite(v)) ? "-" : Number(v).toFixed(d);
  const pair = (a, d) => a ? `${fmt(a[0], d)}, ${fmt(a[1], d)}` : "-";

  // ------------------------------------------------------------------------------------ the view
  function rect() { return vp.getBoundingClientRect(); }
  function screenFromScan(col, row) {
    const r = rect();
    return [r.left + r.width / 2 + (col - st.cx) * st.scale, r.top + r.height / 2 + (row - st.cy) * st.scale];
  }
  function scanFromScreen(x, y) {
    const r = rect();
    return [st.cx + (x - r.left - r.width / 2) / st.scale, st.cy + (y - r.top - r.height / 2) / st.scale];
  }
  function filmFromScan(col, row) {
    const a = st.info && st.info.film_affine;
    if (!a) return null;
    return [a[0][0] * col + a[0][1] * row + a[0][2], a[1][0] * col + a[1][1] * row + a[1][2]];
  }
  function setView(cx, cy, scale) {
    if (scale !== undefined && scale !== null) {
      st.scale = Math.min(64, Math.max(1 / 512, scale));
      st.zoomSet = true;
    }
    st.cx = cx; st.cy = cy;
    render();
  }
  function fit() {
    if (!st.info) return;
    const r = rect();
    const s = Math.min(r.width / st.info.width_px, r.height / st.info.height_px);
    setView((st.info.width_px - 1) / 2, (st.info.height_px - 1) / 2, Math.pow(2, Math.floor(Math.log2(s))));
  }
  function zoom(factor, atX, atY) {
    const r = rect();
    const x = atX === undefined ? r.left + r.width / 2 : atX, y = atY === undefined ? r.top + r.height / 2 : atY;
    const before = scanFromScreen(x, y);
    st.scale = Math.min(64, Math.max(1 / 512, st.scale * factor));
    st.zoomSet = true;
    // keep the scan position under the cursor in place
    st.cx = before[0] - (x - r.left - r.width / 2) / st.scale;
    st.cy = before[1] - (y - r.top - r.height / 2) / st.scale;
    render();
  }

  function render() {
    const info = st.info;
    const r = rect();
    vp.dataset.scale = String(st.scale);
    vp.dataset.cx = String(st.cx);
    vp.dataset.cy = String(st.cy);
    if (!info) { tilesEl.replaceChildren(); svg.replaceChildren(); return; }
    const T = info.tile_px;
    const z = Math.max(0, Math.min(info.levels - 1, Math.floor(Math.log2(1 / st.scale) + 1e-9)));
    const f = Math.pow(2, z), span = T * f;
    const nx = Math.ceil(info.width_px / span), ny = Math.ceil(info.height_px / span);
    const c0 = st.cx - r.width / 2 / st.scale + 0.5, c1 = st.cx + r.width / 2 / st.scale + 0.5;
    const r0 = st.cy - r.height / 2 / st.scale + 0.5, r1 = st.cy + r.height / 2 / st.scale + 0.5;
    const tx0 = Math.max(0, Math.floor(c0 / span)), tx1 = Math.min(nx - 1, Math.floor(c1 / span));
    const ty0 = Math.max(0, Math.floor(r0 / span)), ty1 = Math.min(ny - 1, Math.floor(r1 / span));
    const want = new Set();
    for (let ty = ty0; ty <= ty1; ty++) {
      for (let tx = tx0; tx <= tx1; tx++) {
        const key = `${info.id}/${z}/${tx}/${ty}`;
        want.add(key);
        let img = st.tiles.get(key);
        if (!img) {
          img = new Image();
          img.draggable = false;
          img.alt = "";
          img.src = `/api/tiles/${enc(info.id)}/${z}/${tx}/${ty}.png`;
          st.tiles.set(key, img);
          tilesEl.appendChild(img);
        }
        // the tile's scan extent (the last tile of a reduced level trims the scan edge to whole tile pixels)
        const cw = Math.min(span, info.width_px - tx * span), rh = Math.min(span, info.height_px - ty * span);
        const w = cw < f ? cw : Math.floor(cw / f) * f, h = rh < f ? rh : Math.floor(rh / f) * f;
        img.style.left = `${r.width / 2 + (tx * span - 0.5 - st.cx) * st.scale}px`;
        img.style.top = `${r.height / 2 + (ty * span - 0.5 - st.cy) * st.scale}px`;
        img.style.width = `${w * st.scale}px`;
        img.style.height = `${h * st.scale}px`;
      }
    }
    for (const [key, img] of st.tiles) {
      if (!want.has(key)) { img.remove(); st.tiles.delete(key); }
    }
    tilesEl.classList.toggle("pixelated", st.scale >= 2);
    $("c-zoom").textContent = st.scale >= 1 ? `${st.scale} screen px per scan px (level ${z})`
      : `1 screen px = ${fmt(1 / st.scale, 2)} scan px (level ${z})`;
    drawOverlay();
  }

  function el(name, attrs, parent) {
    const e = document.createElementNS(SVGNS, name);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  function localXY(col, row) {
    const r = rect();
    return [r.width / 2 + (col - st.cx) * st.scale, r.height / 2 + (row - st.cy) * st.scale];
  }
  function drawOverlay() {
    svg.replaceChildren();
    const info = st.info;
    if (!info) return;
    const g = el("g", {}, svg);
    for (const [pid, pr] of Object.entries(info.predictions)) {
      if (pid === st.point) continue;
      const at = pr.adjusted || pr.pos;
      const [x, y] = localXY(at[0], at[1]);
      el("circle", {cx: x, cy: y, r: 6, fill: "none", stroke: "#8bc34a", "stroke-width": 1.5}, g);
      const t = el("text", {x: x + 8, y: y - 6, fill: "#dcedc8", "font-size": 11}, g);
      t.textContent = pid;
    }
    for (const m of info.measurements) {
      if (m.point === st.point) continue;
      const [x, y] = localXY(m.col_px, m.row_px);
      el("path", {d: `M${x - 5},${y}h10M${x},${y - 5}v10`, stroke: "#8bc34a", "stroke-width": 2}, g);
    }
    if (st.residuals) {
      for (const v of info.residuals) {
        const [x, y] = localXY(v.col_px, v.row_px);
        const [x2, y2] = localXY(v.col_px + RESIDUAL_SCALE * v.v_px[0], v.row_px + RESIDUAL_SCALE * v.v_px[1]);
        const color = v.used ? "#40c4ff" : "#ff1744";
        el("circle", {cx: x, cy: y, r: 2, fill: color}, g);
        el("line", {x1: x, y1: y, x2: x2, y2: y2, stroke: color, "stroke-width": 1.5}, g);
      }
    }
    if (st.focus) {
      const v = info.residuals.find((q) => q.point === st.focus);
      if (v) {
        const [x, y] = localXY(v.col_px, v.row_px);
        el("circle", {cx: x, cy: y, r: 12, fill: "none", stroke: "#ffeb3b", "stroke-width": 2, id: "mark-focus"}, g);
      }
    }
    const pr = info.predictions[st.point];
    if (pr && pr.pos) {
      const [x, y] = localXY(pr.pos[0], pr.pos[1]);
      el("circle", {cx: x, cy: y, r: 14, fill: "none", stroke: "#ff9800", "stroke-width": 2, id: "mark-pos"}, g);
    }
    if (pr && pr.adjusted) {
      const [x, y] = localXY(pr.adjusted[0], pr.adjusted[1]);
      el("circle", {cx: x, cy: y, r: 10, fill: "none", stroke: "#00bcd4", "stroke-width": 2, id: "mark-adj",
        "stroke-dasharray": "4 3"}, g);
    }
    const m = current();
    if (m) {
      const [x, y] = localXY(m.col_px, m.row_px);
      el("path", {d: `M${x - 16},${y}h12M${x + 4},${y}h12M${x},${y - 16}v12M${x},${y + 4}v12`, stroke: "#e53935",
        "stroke-width": 2, id: "mark-meas"}, g);
      el("circle", {cx: x, cy: y, r: 1.5, fill: "#e53935"}, g);
    }
  }

  // ------------------------------------------------------------------------------------ state
  function current() {
    if (!st.info) return null;
    return st.info.measurements.find((m) => m.point === st.point) || null;
  }
  function candidates() {
    // the images to step through: those that see the current point (predicted or measured), else every scan
    const sees = (st.overview.sees || {})[st.point];
    const scans = st.overview.images.filter((i) => i.scan).map((i) => i.id);
    return sees && sees.length ? sees : scans;
  }

  async function loadOverview() {
    st.overview = await api("/api/project");
    const o = st.overview;
    $("project").textContent = o.project;
    document.title = `filmtri ${o.project}: measure ground points`;
    $("file").textContent = `measurements file: ${o.measurements_file}`;
    const note = $("note");
    note.hidden = !o.note;
    note.textContent = o.note || "";
    $("res-scale").textContent = String(RESIDUAL_SCALE);
    const keys = $("keys");
    keys.replaceChildren();
    for (const k of o.keys) {
      const tr = document.createElement("tr");
      tr.innerHTML = "<th></th><td></td>";
      tr.children[0].textContent = k.key;
      tr.children[1].textContent = k.does;
      tr.children[1].style.fontFamily = "inherit";
      keys.appendChild(tr);
    }
    renderLists();
  }

  function renderLists() {
    const o = st.overview;
    const ul = $("points");
    ul.replaceChildren();
    for (const p of o.points) {
      const li = document.createElement("li");
      li.dataset.point = p.id;
      li.className = (p.id === st.point ? "current " : "") + (p.n_measured ? "measured" : "");
      li.innerHTML = "<span></span><span class='tag'></span>";
      li.children[0].textContent = p.id;
      li.children[1].textContent = `${p.role}${p.class && p.class !== "full" ? " " + p.class : ""}, ` +
        `${p.n_measured} measured`;
      li.addEventListener("click", () => selectPoint(p.id));
      ul.appendChild(li);
    }
    $("cur-point").textContent = st.point || "-";
    const il = $("images");
    il.replaceChildren();
    const sees = new Set((o.sees || {})[st.point] || []);
    const measured = new Set(o.measurements.filter((m) => m.point === st.point).map((m) => m.image));
    const imgs = o.images.filter((i) => i.scan);
    imgs.sort((a, b) => (sees.has(b.id) - sees.has(a.id)));
    for (const i of imgs) {
      const li = document.createElement("li");
      li.dataset.image = i.id;
      li.className = (i.id === st.image ? "current " : "") + (measured.has(i.id) ? "measured" :
        (sees.has(i.id) ? "" : "none"));
      li.innerHTML = "<span></span><span class='tag'></span>";
      li.children[0].textContent = i.id;
      li.children[1].textContent = measured.has(i.id) ? "measured" : (sees.has(i.id) ? "predicted" : "-");
      li.addEventListener("click", () => selectImage(i.id));
      il.appendChild(li);
    }
    const cur = il.querySelector("li.current");
    if (cur) cur.scrollIntoView({block: "nearest"});
    const cp = ul.querySelector("li.current");
    if (cp) cp.scrollIntoView({block: "nearest"});
  }

  function renderPanel() {
    $("cur-image").textContent = st.image || "-";
    const m = current();
    $("m-px").textContent = m ? pair([m.col_px, m.row_px], 3) : "not measured";
    $("m-film").textContent = m ? pair(filmFromScan(m.col_px, m.row_px), 4) : "-";
    $("m-sigma").textContent = m ? fmt(m.sigma_px, 3) : "-";
    const pr = st.info ? st.info.predictions[st.point] : null;
    $("p-pos").textContent = pr && pr.pos ? pair(pr.pos, 1) : "-";
    $("p-adj").textContent = pr && pr.adjusted ? pair(pr.adjusted, 1) : "-";
    vp.dataset.point = st.point || "";
    vp.dataset.image = st.image || "";
  }

  function updateHash() {
    const h = `#point=${enc(st.focus || st.point || "")}&image=${enc(st.image || "")}` +
      (st.residuals ? "&residuals=1" : "");
    if (location.hash !== h) history.replaceState(null, "", h);
  }

  async function refreshImage(recentre) {
    vp.dataset.ready = "0";
    st.info = await api(`/api/images/${enc(st.image)}`);
    if (recentre) centre();
    renderPanel();
    render();
    vp.dataset.ready = "1";
  }

  function centre() {
    if (!st.info) return;
    const m = current();
    const pr = st.info.predictions[st.point];
    const at = m ? [m.col_px, m.row_px] : (pr ? (pr.adjusted || pr.pos) : null);
    if (!at) { fit(); return; }
    setView(at[0], at[1], st.zoomSet ? st.scale : 1);
  }

  async function selectPoint(pid) {
    st.point = pid;
    st.focus = null;
    const c = candidates();
    if (!st.image || !c.includes(st.image)) st.image = c.length ? c[0] : null;
    renderLists();
    updateHash();
    try {
      if (st.image) await refreshImage(true); else { st.info = null; renderPanel(); render(); }
    } catch (e) { say(e.message, "error"); }
  }

  async function selectImage(im) {
    st.image = im;
    renderLists();
    updateHash();
    try { await refreshImage(true); } catch (e) { st.info = null; renderPanel(); render(); say(e.message, "error"); }
  }

  async function step(list, currentId, delta, select) {
    if (!list.length) return;
    const k = list.indexOf(currentId);
    const next = list[(k < 0 ? 0 : (k + delta + list.length) % list.length)];
    await select(next);
  }

  async function afterChange(text) {
    await loadOverview();
    await refreshImage(false);
    say(text, "ok");
  }

  async function guarded(fn) {
    if (st.busy) return;
    st.busy = true;
    try { await fn(); } catch (e) { say(e.message, "error"); } finally { st.busy = false; }
  }

  function place(col, row) {
    return guarded(async () => {
      if (!st.point || !st.image) { say("choose a point and an image first", "error"); return; }
      const d = await api("/api/measurements", {point: st.point, image: st.image, col_px: col, row_px: row});
      $("refinement").textContent = "";
      await afterChange(`${d.point} in ${d.image}: (${fmt(d.col_px, 2)}, ${fmt(d.row_px, 2)}) px written to ` +
        `${d.file}`);
    });
  }

  function refine() {
    return guarded(async () => {
      const d = await api("/api/refine", {point: st.point, image: st.image});
      const lines = d.matches.map((m) => `${m.reference}: ${m.status}` + (m.status === "ok" ?
        `, shift ${pair(m.shift_px, 3)} px, sigma ${fmt(m.sigma_px, 3)} px, correlation ${fmt(m.correlation, 3)}`
        : ""));
      const head = d.ok ? `refined by ${pair(d.shift_px, 3)} px (sigma ${fmt(d.sigma_px, 3)} px, ` +
        `${d.n_references} reference image${d.n_references > 1 ? "s" : ""})` : d.message;
      $("refinement").textContent = [head, ...lines].join("\n");
      $("refinement").style.whiteSpace = "pre-line";
      vp.dataset.refined = d.ok ? "1" : "0";
      if (d.ok) await afterChange(head); else { say(d.message, "error"); }
    });
  }

  function remove() {
    return guarded(async () => {
      const d = await api("/api/delete", {point: st.point, image: st.image});
      await afterChange(`deleted ${d.point} in ${d.image}`);
    });
  }

  function undo() {
    return guarded(async () => {
      const d = await api("/api/undo", {});
      if (d.point !== st.point || d.image !== st.image) {
        st.point = d.point; st.image = d.image;
        await loadOverview();
        await refreshImage(true);
        updateHash();
      } else {
        await afterChange("");
      }
      say(`undone: ${d.undone} ${d.point} in ${d.image}`, "ok");
    });
  }

  // ------------------------------------------------------------------------------------ input
  vp.addEventListener("pointerdown", (e) => {
    if (e.button !== 0) return;
    vp.focus();
    st.drag = {x: e.clientX, y: e.clientY, cx: st.cx, cy: st.cy, moved: false};
    vp.setPointerCapture(e.pointerId);
  });
  vp.addEventListener("pointermove", (e) => {
    const [c, r] = scanFromScreen(e.clientX, e.clientY);
    st.cursor = [c, r];
    $("c-px").textContent = pair([c, r], 2);
    $("c-film").textContent = pair(filmFromScan(c, r), 4);
    const d = st.drag;
    if (!d) return;
    const dx = e.clientX - d.x, dy = e.clientY - d.y;
    if (Math.abs(dx) + Math.abs(dy) > 3) d.moved = true;
    if (d.moved) { st.cx = d.cx - dx / st.scale; st.cy = d.cy - dy / st.scale; render(); }
  });
  vp.addEventListener("pointerup", (e) => {
    const d = st.drag;
    st.drag = null;
    if (!d || d.moved || e.button !== 0) return;
    const [c, r] = scanFromScreen(e.clientX, e.clientY);
    place(c, r);
  });
  vp.addEventListener("wheel", (e) => {
    e.preventDefault();
    zoom(e.deltaY < 0 ? Math.SQRT2 : Math.SQRT1_2, e.clientX, e.clientY);
  }, {passive: false});
  window.addEventListener("resize", () => render());
  window.addEventListener("hashchange", () => location.reload());  // an address typed or pasted

  document.addEventListener("keydown", (e) => {
    if (e.target && (e.target.tagName === "INPUT" || e.target.tagName === "TEXTAREA")) return;
    if (!st.overview) return;
    const k = e.key;
    const pts = st.overview.points.map((p) => p.id);
    let handled = true;
    if ((k === "z" || k === "Z") && (e.ctrlKey || e.metaKey)) undo();
    else if (e.ctrlKey || e.metaKey || e.altKey) handled = false;
    else if (k === "n") step(candidates(), st.image, 1, selectImage);
    else if (k === "N") step(candidates(), st.image, -1, selectImage);
    else if (k === "p") step(pts, st.point, 1, selectPoint);
    else if (k === "P") step(pts, st.point, -1, selectPoint);
    else if (k === "u") undo();
    else if (k === "r") refine();
    else if (k === "x" || k === "Delete") remove();
    else if (k === "c") centre();
    else if (k === "+" || k === "=") zoom(2);
    else if (k === "-" || k === "_") zoom(0.5);
    else if (k === "0") fit();
    else if (k === "1") setView(st.cx, st.cy, 1);
    else if (k === "v") { st.residuals = !st.residuals; updateHash(); drawOverlay(); }
    else if (k.startsWith("Arrow")) {
      const r = rect(), s = 0.25 / st.scale;
      const dx = k === "ArrowLeft" ? -r.width * s : k === "ArrowRight" ? r.width * s : 0;
      const dy = k === "ArrowUp" ? -r.height * s : k === "ArrowDown" ? r.height * s : 0;
      setView(st.cx + dx, st.cy + dy);
    } else handled = false;
    if (handled) e.preventDefault();
  });
  $("btn-refine").addEventListener("click", () => refine());
  $("btn-delete").addEventListener("click", () => remove());
  $("btn-undo").addEventListener("click", () => undo());

  // the view transform, for scripts and tests: screen (client) px <-> scan px
  window.filmtri = {
    screenFromScan, scanFromScreen, filmFromScan, setView, zoom, fit,
    view: () => ({point: st.point, image: st.image, scale: st.scale, cx: st.cx, cy: st.cy}),
    selectPoint, selectImage,
  };

  async function start() {
    try {
      await loadOverview();
      const h = new URLSearchParams(location.hash.slice(1));
      st.residuals = h.get("residuals") === "1";
      const pts = st.overview.points.map((p) => p.id);
      const want = h.get("point"), im = h.get("image");
      st.point = want && pts.includes(want) ? want : (pts.length ? pts[0] : null);
      if (want && !pts.includes(want)) st.focus = want;  // a tie point (from the review page): shown, not measured
      if (im) await selectImage(im);
      if (st.focus && st.info) {
        const v = st.info.residuals.find((q) => q.point === st.focus);
        if (v) { setView(v.col_px, v.row_px, 2); say(`tie point ${st.focus}: its residual in ${st.image}`, "ok"); }
        else say(`${st.focus} is not a ground point, nor observed in ${st.image}`, "error");
      }
      else if (st.point) await selectPoint(st.point);
      else if (st.overview.images.some((i) => i.scan)) await selectImage(st.overview.images.find((i) => i.scan).id);
    } catch (e) {
      say(e.message, "error");
    }
  }
  start();
})();
