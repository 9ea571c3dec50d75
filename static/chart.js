// A small SVG line chart of a job's learning curve (`progress.curve`): one line per phase, the
// x axis env steps (RL trainers) or epochs (supervised learners), the y axis one metric.

const SVG = "http://www.w3.org/2000/svg";
const COLORS = ["#2459c7", "#c2410c", "#15803d", "#7e22ce", "#b91c1c", "#0e7490", "#a16207"];
const NOT_METRICS = new Set(["phase", "env_steps", "epoch"]);

export function curveMetrics(points) {
  const names = [];
  for (const point of points) {
    for (const [key, value] of Object.entries(point)) {
      if (!NOT_METRICS.has(key) && typeof value === "number" && !names.includes(key)) {
        names.push(key);
      }
    }
  }
  return names;
}

function element(name, attributes, text) {
  const node = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attributes)) node.setAttribute(key, String(value));
  if (text !== undefined) node.textContent = text;
  return node;
}

function label(value) {
  if (!Number.isFinite(value)) return "";
  const magnitude = Math.abs(value);
  if (magnitude >= 1e6) return `${(value / 1e6).toFixed(1)}M`;
  if (magnitude >= 1e4) return `${(value / 1e3).toFixed(0)}k`;
  if (Number.isInteger(value)) return String(value);
  return value.toPrecision(3);
}

// Draw `points` into `svg` (width × height from its viewBox); returns the number of points drawn.
export function drawCurve(svg, points, metric) {
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const [width, height] = [640, 260];
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  const pad = { left: 56, right: 12, top: 12, bottom: 40 };
  const xKey = points.some((point) => typeof point.env_steps === "number") ? "env_steps" : "epoch";
  const usable = points.filter(
    (point) => typeof point[xKey] === "number" && typeof point[metric] === "number",
  );
  svg.dataset.points = String(usable.length);
  if (usable.length === 0) {
    svg.appendChild(element("text", { x: width / 2, y: height / 2, "text-anchor": "middle",
      class: "chart-empty" }, "No learning-curve points yet."));
    return 0;
  }
  const xs = usable.map((point) => point[xKey]);
  const ys = usable.map((point) => point[metric]);
  let [xMin, xMax, yMin, yMax] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  if (xMax === xMin) xMax = xMin + 1;
  if (yMax === yMin) [yMin, yMax] = [yMin - 1, yMax + 1];
  const x = (value) => pad.left + ((value - xMin) / (xMax - xMin)) * (width - pad.left - pad.right);
  const y = (value) => height - pad.bottom - ((value - yMin) / (yMax - yMin)) * (height - pad.top - pad.bottom);

  svg.appendChild(element("rect", { x: pad.left, y: pad.top, width: width - pad.left - pad.right,
    height: height - pad.top - pad.bottom, class: "chart-frame" }));
  for (const [value, anchor] of [[yMin, "end"], [yMax, "end"]]) {
    svg.appendChild(element("text", { x: pad.left - 6, y: y(value) + 4, "text-anchor": anchor,
      class: "chart-tick" }, label(value)));
  }
  for (const value of [xMin, xMax]) {
    svg.appendChild(element("text", { x: x(value), y: height - pad.bottom + 16,
      "text-anchor": "middle", class: "chart-tick" }, label(value)));
  }
  svg.appendChild(element("text", { x: (width + pad.left) / 2, y: height - 6,
    "text-anchor": "middle", class: "chart-axis" }, xKey === "env_steps" ? "env steps" : "epoch"));

  const phases = [];
  for (const point of usable) if (!phases.includes(point.phase ?? "")) phases.push(point.phase ?? "");
  phases.forEach((phase, index) => {
    const color = COLORS[index % COLORS.length];
    const series = usable.filter((point) => (point.phase ?? "") === phase);
    const path = series.map((point) => `${x(point[xKey]).toFixed(1)},${y(point[metric]).toFixed(1)}`);
    svg.appendChild(element("polyline", { points: path.join(" "), fill: "none", stroke: color,
      "stroke-width": 2, class: "chart-line" }));
    if (series.length === 1) {
      svg.appendChild(element("circle", { cx: x(series[0][xKey]), cy: y(series[0][metric]), r: 3,
        fill: color }));
    }
    if (phase) {
      svg.appendChild(element("text", { x: pad.left + 8, y: pad.top + 16 + index * 15,
        fill: color, class: "chart-legend" }, phase));
    }
  });
  return usable.length;
}
