// filmtri review page: the adjustment's coverage, rejected observations, largest |w| and weak parameters.
// Every row that names a point and an image opens the measuring page there (with the residual vectors).
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const SVGNS = "http://www.w3.org/2000/svg";
  const enc = encodeURIComponent;
  const fmt = (v, d) => (v === null || v === undefined || !isFinite(v)) ? "" : Number(v).toFixed(d);

  function link(point, image) {
    const parts = [];
    if (point) parts.push(`point=${enc(point)}`);
    if (image) parts.push(`image=${enc(image)}`, "residuals=1");
    return "/#" + parts.join("&");
  }

  function table(el, columns, rows, linkOf) {
    el.replaceChildren();
    if (!rows.length) {
      const tr = el.insertRow();
      tr.insertCell().textContent = "none";
      return;
    }
    const head = el.createTHead().insertRow();
    for (const c of columns) {
      const th = document.createElement("th");
      th.textContent = c.title || c.key;
      head.appendChild(th);
    }
    const body = el.createTBody();
    for (const r of rows) {
      const tr = body.insertRow();
      for (const c of columns) {
        const td = tr.insertCell();
        const v = r[c.key];
        if (c.digits !== undefined && typeof v === "number") { td.textContent = fmt(v, c.digits); td.className = "num"; }
        else td.textContent = Array.isArray(v) ? v.join(", ") : (v === null || v === undefined ? "" : String(v));
      }
      const href = linkOf ? linkOf(r) : null;
      if (href) {
        tr.className = "link";
        tr.dataset.href = href;
        tr.addEventListener("click", () => { location.href = href; });
      }
    }
  }

  function coverage(d) {
    const svg = $("coverage");
    svg.replaceChildren();
    const xs = [], ys = [];
    for (const f of d.footprints) for (const [x, y] of f.xy_m) { xs.push(x); ys.push(y); }
    for (const p of d.points) { xs.push(p.xy_m[0]); ys.push(p.xy_m[1]); }
    if (!xs.length) return;
    const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
    const pad = 0.03 * Math.max(x1 - x0, y1 - y0, 1);
    // local frame: x east, y north (drawn up)
    svg.setAttribute("viewBox", `${x0 - pad} ${-(y1 + pad)} ${x1 - x0 + 2 * pad} ${y1 - y0 + 2 * pad}`);
    svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
    const unit = (x1 - x0 + 2 * pad) / 1000;
    const add = (name, attrs, parent) => {
      const e = document.createElementNS(SVGNS, name);
      for (const k in attrs) e.setAttribute(k, attrs[k]);
      (parent || svg).appendChild(e);
      return e;
    };
    for (const f of d.footprints) {
      const poly = add("polygon", {points: f.xy_m.map(([x, y]) => `${x},${-y}`).join(" "), class: "fp",
        "stroke-width": unit, "data-image": f.image});
      const title = add("title", {}, poly);
      title.textContent = f.image;
      poly.addEventListener("click", () => { location.href = link(null, f.image); });
      const t = add("text", {x: f.centre_m[0], y: -f.centre_m[1], "text-anchor": "middle",
        "font-size": 11 * unit});
      t.textContent = f.image;
    }
    for (const p of d.points.filter((q) => q.role === "tie")) {
      add("circle", {cx: p.xy_m[0], cy: -p.xy_m[1], r: 1.5 * unit, class: "tie"});
    }
    for (const p of d.points.filter((q) => q.role !== "tie")) {
      const c = add("circle", {cx: p.xy_m[0], cy: -p.xy_m[1], r: 5 * unit, class: p.role, "data-point": p.point});
      const title = add("title", {}, c);
      title.textContent = `${p.point} (${p.role}, ${p.status})`;
      c.addEventListener("click", () => { location.href = link(p.point, null); });
      const t = add("text", {x: p.xy_m[0] + 7 * unit, y: -p.xy_m[1] - 4 * unit, "font-size": 10 * unit});
      t.textContent = p.point;
    }
  }

  async function start() {
    const content = $("content");
    try {
      const o = await (await fetch("/api/project")).json();
      $("project").textContent = o.project || "";
      const r = await fetch("/api/review");
      const d = await r.json();
      if (!r.ok) throw new Error(d.error || `HTTP ${r.status}`);
      if (!d.available) { $("message").textContent = d.message; $("message").className = "message error"; return; }
      const figs = $("figures");
      figs.replaceChildren();
      for (const [k, v] of Object.entries(d.figures)) {
        const tr = figs.insertRow();
        const th = document.createElement("th");
        th.textContent = k;
        tr.appendChild(th);
        tr.insertCell().textContent = typeof v === "number" ? String(Number(v.toPrecision(5))) : String(v);
      }
      coverage(d);
      const sc = $("screening");
      sc.replaceChildren();
      for (const f of d.screening || []) {
        const li = document.createElement("li");
        li.textContent = f.message || JSON.stringify(f);
        sc.appendChild(li);
      }
      if (!(d.screening || []).length) sc.innerHTML = "<li>none</li>";
      const imageLink = (row) => (row.point || row.image) && (row.group === "image" || row.image) ?
        link(row.point || null, row.image || null) : (row.point ? link(row.point, null) : null);
      table($("rejected"), [{key: "group"}, {key: "point"}, {key: "image"}, {key: "component"}, {key: "reason"},
        {key: "round"}, {key: "w_at_rejection", title: "w at rejection", digits: 2},
        {key: "v_at_rejection", title: "v at rejection", digits: 3}, {key: "w_final", title: "w final", digits: 2},
        {key: "unit"}], d.rejected, imageLink);
      table($("largest"), [{key: "group"}, {key: "point"}, {key: "image"}, {key: "component"}, {key: "status"},
        {key: "w", digits: 2}, {key: "v", digits: 3}, {key: "sigma", digits: 3}, {key: "redundancy", digits: 3},
        {key: "mdb", title: "MDB", digits: 3}, {key: "unit"}], d.largest_w, imageLink);
      table($("diagnosis"), [{key: "kind"}, {key: "combination"}, {key: "parameters"},
        {key: "sigma_ratio", title: "sigma ratio", digits: 1}, {key: "action"}, {key: "effect"}, {key: "remedy"}],
        d.diagnosis, null);
      content.dataset.ready = "1";
    } catch (e) {
      $("message").textContent = e.message;
      $("message").className = "message error";
    }
  }
  start();
})();
