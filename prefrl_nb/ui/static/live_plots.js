// The panel's four live plots, drawn here from the numbers the kernel sends
// (prefrl_nb/ui/live_plots.py: plot_data), with uPlot, which precedes this file in the
// widget's module (static/uPlot.iife.min.js defines `uPlot`). The kernel draws nothing.

const C = {
  blue: "#1f77b4", orange: "#ff7f0e", green: "#2ca02c", red: "#d62728",
  purple: "#9467bd", grey: "#737373",
};

const HEIGHT = 210;

function fmt(x) {
  return x === null || x === undefined ? "–" : Number(x).toPrecision(3).replace(/\.?0+$/, "");
}

function line(label, stroke, extra = {}) {
  return { label, stroke, width: 1.5, spanGaps: true, points: { show: false }, ...extra };
}

function dots(label, fill, size = 4, extra = {}) {
  return {
    label, stroke: fill, fill, width: 0, paths: () => null,
    points: { show: true, size, stroke: fill, fill, width: 0 }, ...extra,
  };
}

function axis(label, extra = {}) {
  return { label, labelSize: 18, size: 46, font: "11px sans-serif", labelFont: "11px sans-serif",
    ...extra };
}

// Each builder returns null (with the note to show) or [title, opts, data].
function segmentsPlot(d) {
  const s = d.segments;
  if (!d.truth) {
    if (!s.n) return { note: "no reward model yet: nothing to show",
                       title: "no true reward: predicted segment returns only" };
    const centres = s.counts.map((_, i) => (s.edges[i] + s.edges[i + 1]) / 2);
    return {
      title: `no true reward: predicted segment returns only (${s.n} segments)`,
      opts: {
        scales: { x: { time: false } },
        axes: [axis("predicted segment return"), axis("segments")],
        series: [{ label: "predicted return" },
                 { label: "segments", stroke: C.blue, fill: C.blue + "99",
                   paths: uPlot.paths.bars({ size: [0.95, 100] }), points: { show: false } }],
      },
      data: [centres, s.counts],
    };
  }
  if (!s.n) return { note: d.fits.labels.length
                       ? "the reward model's view of fresh segments shows while the session runs"
                       : "no reward model yet: nothing to compare",
                     title: "predicted vs true segment return" };
  return {
    title: `predicted vs true segment return (r = ${fmt(s.r)}, ${s.n} segments)`,
    opts: {
      scales: { x: { time: false } },
      axes: [axis("true return"), axis("predicted return")],
      series: [{ label: "true return" }, dots("predicted return", C.blue + "88", 5)],
    },
    data: [s.true, s.pred],
  };
}

function episodePlot(d) {
  const e = d.episode;
  const title = d.truth ? "reward along a recent episode"
                        : "reward along a recent episode (no true reward: r̂ only)";
  if (!e.pred.length) return { note: d.fits.labels.length
                                ? "the agent's next episode, scored by r̂, shows while the session runs"
                                : "no episode scored by a reward model yet", title };
  const steps = e.pred.map((_, i) => i);
  const series = [{ label: "step" }, line("predicted r̂", C.orange)];
  const axes = [axis("step"), axis("predicted r̂", { stroke: C.orange })];
  const data = [steps, e.pred];
  const scales = { x: { time: false } };
  if (e.true) {
    series.push(line("true r", C.green, { scale: "true" }));
    axes.push(axis("true r", { scale: "true", side: 1, grid: { show: false }, stroke: C.green }));
    scales.true = {};
    data.push(e.true);
  }
  return { title, opts: { scales, axes, series }, data };
}

function ticksAtTop(xs, colour) {
  // Short ticks hanging from the top of the plot: where the agent's reward changed.
  return (u) => {
    const ctx = u.ctx;
    const top = u.bbox.top;
    const len = 9 * devicePixelRatio;
    ctx.save();
    ctx.strokeStyle = colour;
    ctx.lineWidth = 1.3 * devicePixelRatio;
    ctx.beginPath();
    for (const x of xs) {
      const px = u.valToPos(x, "x", true);
      if (px < u.bbox.left || px > u.bbox.left + u.bbox.width) continue;
      ctx.moveTo(px, top);
      ctx.lineTo(px, top + len);
    }
    ctx.stroke();
    ctx.restore();
  };
}

function returnsPlot(d) {
  const r = d.returns;
  if (!d.truth) {
    const title = "no true reward: labels given over timesteps";
    if (!r.x.length) return { note: "no labels yet", title };
    return {
      title,
      opts: {
        scales: { x: { time: false } },
        axes: [axis("timestep"), axis("labels")],
        series: [{ label: "timestep" },
                 line("labels", C.purple, { paths: uPlot.paths.stepped({ align: 1 }) })],
      },
      data: [r.x, r.y[0]],
    };
  }
  const title = "agent's true episode return";
  if (!r.x.length) return { note: "no finished episode yet", title };
  const [train, evals, baseline] = r.y;
  const series = [{ label: "timestep" }, dots(r.names[0], C.blue + "59", 4)];
  const data = [r.x, train];
  if (evals.some((v) => v !== null)) {
    series.push(line(r.names[1], C.blue, { points: { show: true, size: 6, fill: C.blue } }));
    data.push(evals);
  }
  if (baseline.some((v) => v !== null)) {
    series.push(line(r.names[2], C.red, { dash: [6, 4] }));
    data.push(baseline);
  }
  const opts = {
    scales: { x: { time: false } },
    axes: [axis("timestep"), axis("true return")],
    series,
  };
  if (r.refits.length) {
    opts.hooks = { draw: [ticksAtTop(r.refits, C.green)] };
    opts.scales.y = { range: (u, lo, hi) => [lo, hi + 0.14 * (hi - lo || 1)] };
  }
  return {
    title: r.refits.length ? `${title} (ticks: reward model refitted, ${r.refits.length}×)`
                           : title,
    opts, data,
  };
}

function fitsPlot(d) {
  const f = d.fits;
  const title = "reward model: loss and L2 coefficient";
  if (!f.labels.length) {
    return { note: "not fitted yet: needs two answers other than “can't tell”", title };
  }
  const positive = f.l2.every((v) => v !== null && v > 0);
  return {
    title,
    opts: {
      scales: { x: { time: false }, l2: positive ? { distr: 3 } : {} },
      axes: [axis("labels"), axis("Bradley–Terry loss"),
             axis("L2 λ", { scale: "l2", side: 1, grid: { show: false } })],
      series: [
        { label: "labels" },
        line("train loss", C.blue, { points: { show: true, size: 5 } }),
        line("validation loss", C.orange, { points: { show: true, size: 5 } }),
        line("L2 λ (mean of members)", C.grey, { scale: "l2", dash: [5, 4],
                                                points: { show: true, size: 5 } }),
      ],
    },
    data: [f.labels, f.train, f.val, f.l2],
  };
}

const BUILDERS = [segmentsPlot, episodePlot, returnsPlot, fitsPlot];

function render({ model, el }) {
  const root = document.createElement("div");
  root.className = "prefrl-live-plots";
  el.appendChild(root);
  const cells = BUILDERS.map(() => {
    const cell = document.createElement("div");
    cell.className = "prefrl-plot";
    const title = document.createElement("div");
    title.className = "prefrl-plot-title";
    const body = document.createElement("div");
    body.className = "prefrl-plot-body";
    cell.append(title, body);
    root.appendChild(cell);
    return { cell, title, body, plot: null };
  });
  let drawn = 0;

  const width = (cell) => Math.max(200, Math.floor(cell.getBoundingClientRect().width) - 4);

  function draw() {
    const d = model.get("data");
    if (!d || d.truth === undefined) return;
    BUILDERS.forEach((build, i) => {
      const c = cells[i];
      const spec = build(d);
      c.title.textContent = spec.title;
      if (c.plot) {
        c.plot.destroy();
        c.plot = null;
      }
      c.body.textContent = "";
      if (spec.note) {
        const note = document.createElement("div");
        note.className = "prefrl-plot-note";
        note.textContent = spec.note;
        c.body.appendChild(note);
        return;
      }
      const opts = { width: width(c.cell), height: HEIGHT, legend: { show: true },
                     cursor: { points: { show: false } }, ...spec.opts };
      c.plot = new uPlot(opts, spec.data, c.body);
    });
    drawn += 1;
    root.dataset.drawn = String(drawn);
  }

  const resize = new ResizeObserver(() => {
    for (const c of cells) if (c.plot) c.plot.setSize({ width: width(c.cell), height: HEIGHT });
  });
  resize.observe(root);
  model.on("change:data", draw);
  draw();
  return () => {
    resize.disconnect();
    model.off("change:data", draw);
    for (const c of cells) if (c.plot) c.plot.destroy();
  };
}

export default { render };
