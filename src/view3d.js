// RAUL's 3-D view (src/view3d.rs): the CT surface, a trajectory coloured by time, gaps and
// calyces, drawn on a 2-D canvas (painter's algorithm, orthographic). No library, no network.
(function () {
  "use strict";
  // Viridis, five stops.
  var STOPS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  function viridis(t) {
    t = Math.min(1, Math.max(0, t)) * (STOPS.length - 1);
    var i = Math.min(STOPS.length - 2, Math.floor(t)), f = t - i, a = STOPS[i], b = STOPS[i + 1];
    return "rgb(" + [0, 1, 2].map(function (k) { return Math.round(a[k] + (b[k] - a[k]) * f); }).join(",") + ")";
  }
  var STATUS = { visited: "#1a9850", missed: "#d73027", unknown: "#f39c12" };

  function View(root) {
    var data = JSON.parse(root.querySelector('script[type="application/json"]').textContent);
    var canvas = root.querySelector("canvas"), ctx = canvas.getContext("2d");
    var select = root.querySelector("select"), summary = root.querySelector(".summary");
    var V = data.v, F = data.f, nv = V.length / 3, nf = F.length / 3;
    var lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (var i = 0; i < nv; i++) {
      for (var k = 0; k < 3; k++) {
        lo[k] = Math.min(lo[k], V[3 * i + k]);
        hi[k] = Math.max(hi[k], V[3 * i + k]);
      }
    }
    var centre = [0, 1, 2].map(function (k) { return (lo[k] + hi[k]) / 2; });
    var radius = Math.max(1e-6, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);
    // Seen from the front (anterior), turned a little, superior up: the patient's right on the left.
    var yaw0 = 0.4, pitch0 = 0.2, yaw = yaw0, pitch = pitch0, zoom = 1;
    var query = 0;
    data.queries.forEach(function (q, n) {
      var o = document.createElement("option");
      o.value = String(n);
      o.textContent = q.id + (q.group ? " (" + q.group + ")" : "");
      select.appendChild(o);
    });
    if (!data.queries.length) { select.disabled = true; }
    var proj = new Float64Array(3 * nv);

    // RAS (or LPS, the same up to the sign of x and y) to screen: x right, y up, z to the viewer.
    function transform(x, y, z, out, o) {
      var sx = data.frame === "LPS" ? 1 : -1, sy = data.frame === "LPS" ? -1 : 1;
      var px = sx * (x - centre[0]), py = sy * (y - centre[1]), pz = z - centre[2];
      // Screen basis before turning: X = px, Y = pz, depth = py (anterior towards the viewer).
      var cy = Math.cos(yaw), syw = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
      var X = cy * px + syw * py, D = -syw * px + cy * py, Y = pz;
      var Y2 = cp * Y - sp * D, D2 = sp * Y + cp * D;
      var s = zoom * 0.46 * Math.min(canvas.width, canvas.height) / radius;
      out[o] = canvas.width / 2 + s * X;
      out[o + 1] = canvas.height / 2 - s * Y2;
      out[o + 2] = D2;
    }

    function draw() {
      ctx.setTransform(1, 0, 0, 1, 0, 0);
      ctx.clearRect(0, 0, canvas.width, canvas.height);
      for (var i = 0; i < nv; i++) { transform(V[3 * i], V[3 * i + 1], V[3 * i + 2], proj, 3 * i); }
      // Triangles far to near, shaded by how much they face the viewer.
      var order = new Array(nf), depth = new Float64Array(nf);
      for (var t = 0; t < nf; t++) {
        order[t] = t;
        depth[t] = proj[3 * F[3 * t] + 2] + proj[3 * F[3 * t + 1] + 2] + proj[3 * F[3 * t + 2] + 2];
      }
      order.sort(function (a, b) { return depth[a] - depth[b]; });
      for (var n = 0; n < nf; n++) {
        var t2 = order[n], a = 3 * F[3 * t2], b = 3 * F[3 * t2 + 1], c = 3 * F[3 * t2 + 2];
        var ux = proj[b] - proj[a], uy = proj[b + 1] - proj[a + 1], uz = proj[b + 2] - proj[a + 2];
        var vx = proj[c] - proj[a], vy = proj[c + 1] - proj[a + 1], vz = proj[c + 2] - proj[a + 2];
        var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
        var len = Math.hypot(nx, ny, nz) || 1;
        var shade = 0.45 + 0.55 * Math.abs(nz / len);
        var r = Math.round(205 * shade), g = Math.round(160 * shade), bl = Math.round(140 * shade);
        ctx.fillStyle = "rgba(" + r + "," + g + "," + bl + ",0.22)";
        ctx.beginPath();
        ctx.moveTo(proj[a], proj[a + 1]);
        ctx.lineTo(proj[b], proj[b + 1]);
        ctx.lineTo(proj[c], proj[c + 1]);
        ctx.closePath();
        ctx.fill();
      }
      var drawn = nf + " triangles";
      var q = data.queries[query];
      if (q) { drawn += drawQuery(q); }
      root.setAttribute("data-drawn", drawn);
    }

    function drawQuery(q) {
      var p = [0, 0, 0], prev = null, prevT = 0, localized = 0, gaps = 0, gapFrom = null;
      var times = q.t.filter(function (t) { return typeof t === "number" && isFinite(t); });
      var t0 = times.length ? times[0] : 0, t1 = times.length ? times[times.length - 1] : 1;
      var span = Math.max(1e-9, t1 - t0);
      ctx.lineCap = "round";
      for (var i = 0; i < q.t.length; i++) {
        var x = q.p[i];
        if (!x) {
          if (prev && !gapFrom) { gapFrom = prev; }
          prev = null;
          continue;
        }
        transform(x[0], x[1], x[2], p, 0);
        var here = [p[0], p[1]];
        if (gapFrom) {
          ctx.strokeStyle = "#888";
          ctx.lineWidth = 1.5;
          ctx.setLineDash([5, 4]);
          ctx.beginPath();
          ctx.moveTo(gapFrom[0], gapFrom[1]);
          ctx.lineTo(here[0], here[1]);
          ctx.stroke();
          ctx.setLineDash([]);
          gaps++;
          gapFrom = null;
        } else if (prev) {
          ctx.strokeStyle = viridis((0.5 * (q.t[i] + prevT) - t0) / span);
          ctx.lineWidth = 2.5;
          ctx.beginPath();
          ctx.moveTo(prev[0], prev[1]);
          ctx.lineTo(here[0], here[1]);
          ctx.stroke();
        }
        prev = here;
        prevT = q.t[i];
        localized++;
      }
      var labels = [];
      (q.calyces || []).forEach(function (c) {
        transform(c.tip_mm[0], c.tip_mm[1], c.tip_mm[2], p, 0);
        ctx.fillStyle = STATUS[c.status] || "#555";
        ctx.strokeStyle = "#fff";
        ctx.lineWidth = 1.5;
        ctx.beginPath();
        ctx.arc(p[0], p[1], 6, 0, 2 * Math.PI);
        ctx.fill();
        ctx.stroke();
        ctx.fillStyle = "#222";
        ctx.font = "11px sans-serif";
        // Labels of calyces close in the view would overlap: move a label down until free.
        var w = ctx.measureText(c.name).width, x = p[0] + 8, y = p[1] - 6;
        for (var tries = 0; tries < 8; tries++) {
          var hit = labels.some(function (b) {
            return x < b[0] + b[2] && b[0] < x + w && y - 10 < b[1] && b[1] - 10 < y;
          });
          if (!hit) { break; }
          y += 12;
        }
        labels.push([x, y, w]);
        ctx.fillText(c.name, x, y);
      });
      legend(t0, t1, q);
      var reached = (q.calyces || []).filter(function (c) { return c.status === "visited"; }).length;
      summary.textContent = localized + " of " + q.t.length + " frames localized" +
        (gaps ? ", " + gaps + " gap(s) dashed" : "") +
        (q.calyces && q.calyces.length ? ", " + reached + " of " + q.calyces.length + " calyces reached" : "");
      return ", " + localized + " points, " + gaps + " gaps, " + (q.calyces || []).length + " calyces";
    }

    function legend(t0, t1, q) {
      var x = 12, y = canvas.height - 22, w = 160;
      for (var i = 0; i < w; i++) {
        ctx.fillStyle = viridis(i / (w - 1));
        ctx.fillRect(x + i, y, 1, 8);
      }
      ctx.fillStyle = "#222";
      ctx.font = "11px sans-serif";
      ctx.fillText(t0.toFixed(1) + " s", x, y - 3);
      ctx.fillText(t1.toFixed(1) + " s", x + w - 28, y - 3);
      var lx = x + w + 20;
      [["visited", "reached"], ["missed", "missed"], ["unknown", "unknown (gap)"]].forEach(function (s) {
        if (!(q.calyces || []).length) { return; }
        ctx.fillStyle = STATUS[s[0]];
        ctx.beginPath();
        ctx.arc(lx + 5, y + 4, 5, 0, 2 * Math.PI);
        ctx.fill();
        ctx.fillStyle = "#222";
        ctx.fillText(s[1], lx + 13, y + 8);
        lx += 24 + ctx.measureText(s[1]).width;
      });
      ctx.strokeStyle = "#888";
      ctx.setLineDash([5, 4]);
      ctx.beginPath();
      ctx.moveTo(lx, y + 4);
      ctx.lineTo(lx + 22, y + 4);
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillText("not localized", lx + 26, y + 8);
    }

    var dragging = null;
    canvas.addEventListener("pointerdown", function (e) {
      dragging = [e.clientX, e.clientY];
      if (canvas.setPointerCapture) { canvas.setPointerCapture(e.pointerId); }
    });
    canvas.addEventListener("pointermove", function (e) {
      if (!dragging) { return; }
      yaw += 0.01 * (e.clientX - dragging[0]);
      pitch = Math.max(-1.55, Math.min(1.55, pitch + 0.01 * (e.clientY - dragging[1])));
      dragging = [e.clientX, e.clientY];
      draw();
    });
    canvas.addEventListener("pointerup", function () { dragging = null; });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      zoom = Math.max(0.3, Math.min(8, zoom * Math.exp(-0.0015 * e.deltaY)));
      draw();
    }, { passive: false });
    canvas.addEventListener("dblclick", function () { yaw = yaw0; pitch = pitch0; zoom = 1; draw(); });
    select.addEventListener("change", function () { query = Number(select.value); draw(); });
    draw();
  }

  var views = document.querySelectorAll(".view3d");
  for (var i = 0; i < views.length; i++) {
    try {
      View(views[i]);
    } catch (e) {
      views[i].setAttribute("data-error", String(e));
      console.error("RAUL 3-D view: " + e);
    }
  }
})();
