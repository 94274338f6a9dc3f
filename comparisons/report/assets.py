"""The report page's inline stylesheet and script (no external resources of any kind)."""

CSS = """
:root { --fg: #1d1d1f; --muted: #5f6368; --line: #d9d9de; --bg: #ffffff; --alt: #f5f6f8; }
* { box-sizing: border-box; }
body { margin: 0 auto; max-width: 1100px; padding: 1.2rem 1.5rem 3rem; color: var(--fg);
       background: var(--bg); font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto,
       "Helvetica Neue", Arial, sans-serif; }
h1 { font-size: 1.6rem; margin: 0.4rem 0 0.2rem; }
h2 { font-size: 1.2rem; margin: 2rem 0 0.6rem; padding-bottom: 0.2rem;
     border-bottom: 1px solid var(--line); }
nav a { margin-right: 0.9rem; color: #1a5fb4; text-decoration: none; }
nav { margin: 0.4rem 0 1rem; font-size: 0.92rem; }
.muted { color: var(--muted); }
table { border-collapse: collapse; margin: 0.4rem 0 0.8rem; font-size: 0.88rem; }
th, td { border: 1px solid var(--line); padding: 0.25rem 0.5rem; text-align: left;
         vertical-align: top; }
th { background: var(--alt); font-weight: 600; }
table.metrics td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.metrics { display: block; overflow-x: auto; max-width: 100%; }
table.metrics th { white-space: nowrap; }
table.metrics td.num { min-width: 6.5rem; }
table.metrics { font-size: 0.84rem; }
table.kv th { width: 13rem; }
.difficulty { display: flex; gap: 2rem; flex-wrap: wrap; align-items: flex-start; }
.difficulty table.kv th { width: auto; max-width: 24rem; }
caption { text-align: left; font-weight: 600; padding: 0.2rem 0; }
pre { background: var(--alt); padding: 0.6rem; overflow-x: auto; font-size: 0.8rem;
      max-height: 28rem; }
.badge { display: inline-block; padding: 0.05rem 0.5rem; border-radius: 0.7rem;
         font-weight: 600; font-size: 0.85rem; }
.badge.ok { background: #d7f2dc; color: #14632a; }
.badge.fail { background: #fadadd; color: #8a1c24; }
.badge.none { background: var(--alt); color: var(--muted); }
figure { margin: 1rem 0 1.6rem; }
figure img { max-width: 100%; height: auto; border: 1px solid var(--line); }
figcaption { color: var(--muted); font-size: 0.88rem; margin-top: 0.2rem; }
.swatch { display: inline-block; width: 0.8rem; height: 0.8rem; border-radius: 0.15rem;
          vertical-align: -0.1rem; margin-right: 0.3rem; }
#step-controls { display: flex; align-items: center; gap: 0.8rem; flex-wrap: wrap;
                 margin: 0.4rem 0; }
#step-slider { flex: 1 1 24rem; }
#step-label { font-variant-numeric: tabular-nums; min-width: 18rem; }
#step-legend label { margin-right: 1.1rem; white-space: nowrap; font-size: 0.9rem; }
#step-canvas { width: 100%; max-width: 960px; height: auto; border: 1px solid var(--line);
               background: #fff; }
button { font: inherit; padding: 0.15rem 0.7rem; }
"""

JS = r"""
(function () {
  "use strict";
  var payload = JSON.parse(document.getElementById("step-data").textContent);
  var data = payload.view, colors = payload.colors;
  var canvas = document.getElementById("step-canvas");
  var slider = document.getElementById("step-slider");
  var label = document.getElementById("step-label");
  var legend = document.getElementById("step-legend");
  var play = document.getElementById("step-play");
  var ctx = canvas.getContext("2d");
  var n = data.steps.length;
  var shown = data.estimators.map(function () { return true; });
  var counts = [];

  // Scene bounds over everything that can be drawn, so that the view does not jump.
  var xmin = Infinity, xmax = -Infinity, ymin = Infinity, ymax = -Infinity;
  function grow(x, y) {
    if (x === null || y === null || !isFinite(x) || !isFinite(y)) { return; }
    xmin = Math.min(xmin, x); xmax = Math.max(xmax, x);
    ymin = Math.min(ymin, y); ymax = Math.max(ymax, y);
  }
  (data.truth.xy || []).forEach(function (p) { if (p) { grow(p[0], p[1]); } });
  data.truth.landmarks.forEach(function (p) { grow(p[0], p[1]); });
  data.estimators.forEach(function (e) {
    e.pose.forEach(function (p) { grow(p[0], p[1]); });
    e.landmarks.forEach(function (f) {
      if (f) { for (var j = 0; j + 4 < f.length; j += 5) { grow(f[j], f[j + 1]); } }
    });
  });
  if (!isFinite(xmin)) { xmin = -1; xmax = 1; ymin = -1; ymax = 1; }
  var W = canvas.width, H = canvas.height, margin = 24;
  var span = Math.max(xmax - xmin, ymax - ymin, 1e-9);
  var scale = Math.min((W - 2 * margin) / Math.max(xmax - xmin, span * 1e-3),
                       (H - 2 * margin) / Math.max(ymax - ymin, span * 1e-3)) * 0.94;
  var cx = 0.5 * (xmin + xmax), cy = 0.5 * (ymin + ymax);
  function px(x) { return W / 2 + (x - cx) * scale; }
  function py(y) { return H / 2 - (y - cy) * scale; }

  function ellipse(x, y, a, b, phi) {
    if (x === null || a === null || b === null || phi === null) { return; }
    ctx.beginPath();
    // The canvas's y axis points down: angles turn the other way.
    ctx.ellipse(px(x), py(y), Math.max(a * scale, 0.5), Math.max(b * scale, 0.5), -phi,
                0, 2 * Math.PI);
    ctx.stroke();
  }
  function star(x, y, r) {
    ctx.beginPath();
    for (var j = 0; j < 10; j++) {
      var ang = -Math.PI / 2 + j * Math.PI / 5, rr = j % 2 ? r * 0.45 : r;
      ctx.lineTo(px(x) + rr * Math.cos(ang), py(y) + rr * Math.sin(ang));
    }
    ctx.closePath(); ctx.stroke();
  }
  function robot(x, y, th, color) {
    var r = 9, X = px(x), Y = py(y);
    ctx.save(); ctx.translate(X, Y); ctx.rotate(-th);
    ctx.beginPath(); ctx.moveTo(r * 1.4, 0); ctx.lineTo(-r, r * 0.8); ctx.lineTo(-r * 0.5, 0);
    ctx.lineTo(-r, -r * 0.8); ctx.closePath();
    ctx.fillStyle = color; ctx.globalAlpha = 0.9; ctx.fill();
    ctx.globalAlpha = 1; ctx.strokeStyle = "#000"; ctx.lineWidth = 0.8; ctx.stroke();
    ctx.restore();
  }
  function niceLength(target) {
    var p = Math.pow(10, Math.floor(Math.log10(target))), m = target / p;
    return (m >= 5 ? 5 : m >= 2 ? 2 : 1) * p;
  }
  function scaleBar() {
    var len = niceLength((W * 0.2) / scale), x0 = margin, y0 = H - margin * 0.6;
    ctx.strokeStyle = "#333"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x0 + len * scale, y0); ctx.stroke();
    ctx.fillStyle = "#333"; ctx.font = "12px sans-serif";
    ctx.fillText(len + " " + data.unit, x0 + len * scale + 6, y0 + 4);
  }

  function draw(i) {
    ctx.clearRect(0, 0, W, H);
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
    var txy = data.truth.xy;
    if (txy) {
      ctx.lineWidth = 1; ctx.strokeStyle = "#cfcfcf"; ctx.beginPath();
      txy.forEach(function (p) { if (p) { ctx.lineTo(px(p[0]), py(p[1])); } }); ctx.stroke();
      ctx.lineWidth = 1.6; ctx.strokeStyle = "#000"; ctx.beginPath();
      for (var j = 0; j <= i; j++) { if (txy[j]) { ctx.lineTo(px(txy[j][0]), py(txy[j][1])); } }
      ctx.stroke();
      if (txy[i]) {
        ctx.fillStyle = "#000"; ctx.beginPath();
        ctx.arc(px(txy[i][0]), py(txy[i][1]), 4, 0, 2 * Math.PI); ctx.fill();
      }
    }
    ctx.strokeStyle = "#000"; ctx.lineWidth = 1.2;
    data.truth.landmarks.forEach(function (p) { star(p[0], p[1], 8); });
    counts = [];
    data.estimators.forEach(function (e, k) {
      var color = colors[e.name] || "#555";
      var f = e.landmarks[i], nl = f ? f.length / 5 : null;
      counts.push(nl);
      if (!shown[k]) { return; }
      ctx.strokeStyle = color; ctx.lineWidth = 1; ctx.globalAlpha = 0.6; ctx.beginPath();
      for (var j = 0; j <= i; j++) { var q = e.pose[j]; ctx.lineTo(px(q[0]), py(q[1])); }
      ctx.stroke(); ctx.globalAlpha = 1;
      if (f) {
        ctx.lineWidth = 1.2;
        for (var m = 0; m + 4 < f.length; m += 5) {
          ctx.strokeStyle = color; ellipse(f[m], f[m + 1], f[m + 2], f[m + 3], f[m + 4]);
          ctx.fillStyle = color; ctx.beginPath();
          ctx.arc(px(f[m]), py(f[m + 1]), 3, 0, 2 * Math.PI); ctx.fill();
        }
      }
      var s = e.samples[i];
      if (s) {
        ctx.fillStyle = color; ctx.globalAlpha = 0.55;
        for (var t = 0; t + 1 < s.length; t += 2) { ctx.fillRect(px(s[t]) - 1.5, py(s[t + 1]) - 1.5, 3, 3); }
        ctx.globalAlpha = 1;
      }
      var p = e.pose[i];
      ctx.strokeStyle = color; ctx.lineWidth = 1.2; ctx.setLineDash([4, 3]);
      ellipse(p[0], p[1], p[3], p[4], p[5]); ctx.setLineDash([]);
      robot(p[0], p[1], p[2], color);
    });
    scaleBar();
    var k = data.steps[i], t = data.time[i];
    label.textContent = "step " + k + " of " + (data.num_steps - 1) +
      (t === null || t === undefined ? "" : " · t = " + t.toFixed(2) + " s") +
      " · " + data.observations[i] + " observations";
    data.estimators.forEach(function (e, j) {
      var el = document.getElementById("step-count-" + j);
      if (el) { el.textContent = counts[j] === null ? "" : " (" + counts[j] + " landmarks)"; }
    });
  }

  data.estimators.forEach(function (e, j) {
    var lab = document.createElement("label");
    var box = document.createElement("input");
    box.type = "checkbox"; box.checked = true;
    box.addEventListener("change", function () { shown[j] = box.checked; draw(+slider.value); });
    var sw = document.createElement("span");
    sw.className = "swatch"; sw.style.background = colors[e.name] || "#555";
    var cnt = document.createElement("span"); cnt.id = "step-count-" + j;
    lab.appendChild(box); lab.appendChild(sw);
    lab.appendChild(document.createTextNode(e.name + (e.has_samples ? " + particles" : "")));
    lab.appendChild(cnt);
    legend.appendChild(lab);
  });
  slider.max = String(Math.max(n - 1, 0));
  slider.addEventListener("input", function () { draw(+slider.value); });
  var timer = null;
  play.addEventListener("click", function () {
    if (timer !== null) { clearInterval(timer); timer = null; play.textContent = "Play"; return; }
    play.textContent = "Pause";
    timer = setInterval(function () {
      var v = +slider.value + 1;
      if (v >= n) { clearInterval(timer); timer = null; play.textContent = "Play"; return; }
      slider.value = String(v); draw(v);
    }, 80);
  });
  if (n > 0) { draw(0); } else { label.textContent = "no steps"; }
})();
"""
