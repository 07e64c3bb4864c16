// caldec dashboard: plain JavaScript and SVG, no libraries, everything from the API.
"use strict";

const COLORS = ["#2b6cb0", "#dd6b20", "#2f855a", "#b83280", "#6b46c1", "#c53030", "#319795",
                "#975a16", "#4a5568", "#d69e2e"];
const SVG = "http://www.w3.org/2000/svg";
const state = { policy: null, current: null };

function key() { return sessionStorage.getItem("caldec-key") || ""; }

function status(text) { document.getElementById("status").textContent = text || ""; }

async function request(path, options = {}) {
  const headers = { "Content-Type": "application/json", ...(options.headers || {}) };
  if (key()) headers.Authorization = "Bearer " + key();
  const response = await fetch(path, { ...options, headers });
  let body = null;
  try { body = await response.json(); } catch (e) { body = null; }
  if (response.status === 401) {
    document.getElementById("key-form").hidden = false;
    status("this server needs an API key (keys mode): enter one above");
  }
  if (!response.ok || body === null) {
    const error = new Error((body && body.detail) || response.statusText || "not JSON");
    error.status = response.status;
    throw error;
  }
  return { body, next: response.headers.get("X-Next-Cursor") };
}

async function api(path, options = {}) { return (await request(path, options)).body; }

// every page of a cursor-paged list (the server's pages hold at most CALDEC_PAGE_LIMIT)
async function allPages(path, most = 100) {
  let items = [], after = null;
  for (let page = 0; page < most; page++) {
    const sep = path.includes("?") ? "&" : "?";
    const { body, next } = await request(after ? `${path}${sep}after=${after}` : path);
    items = items.concat(body);
    if (!next) break;
    after = next;
  }
  return items;
}

function el(tag, attrs = {}, text) {
  const node = document.createElementNS(SVG, tag);
  for (const [name, value] of Object.entries(attrs)) node.setAttribute(name, value);
  if (text !== undefined) node.textContent = text;
  return node;
}

function fmt(value, digits = 3) {
  if (value === null || value === undefined) return "–";
  if (typeof value !== "number") return String(value);
  return Math.abs(value) >= 1000 ? value.toFixed(0) : Number(value.toPrecision(digits)).toString();
}

function empty(svg, text) {
  svg.replaceChildren(el("text", { x: 240, y: 110, "text-anchor": "middle", class: "empty" }, text));
}

// the x values to label, each one of the data's (so that no tick names a version or a bucket
// that is not there): every distinct one when there are few, else the first, middle and last;
// no label twice
function xTicks(xs, labels) {
  const distinct = [...new Set(xs)].sort((a, b) => a - b);
  const x0 = distinct[0], x1 = distinct[distinct.length - 1];
  const ticks = distinct.length <= 6 ? distinct : [x0, distinct[distinct.length >> 1], x1];
  const seen = new Set();
  return ticks.filter((x) => !seen.has(labels(x)) && seen.add(labels(x)));
}

// series: [{name, points: [[x, y], ...]}]; x numeric; labels(x) for the axis; xTitle and
// yTitle name the axes; note (if any) is written under the plot
function lineChart(svg, series, { labels = fmt, yMin, yMax, diagonal = false, dots = false,
                                  xTitle = "", yTitle = "" } = {}) {
  const points = series.flatMap((s) => s.points).filter((p) => p[1] !== null);
  if (!points.length) return empty(svg, "nothing in this range yet");
  const W = 480, H = 220, L = 66, R = 24, T = 10, B = 52;
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]);
  let x0 = Math.min(...xs), x1 = Math.max(...xs);
  // zero is always in range (a tiny spread far from it is not magnified into a cliff)
  let y0 = yMin ?? Math.min(0, ...ys), y1 = yMax ?? Math.max(0, ...ys);
  if (x0 === x1) { x0 -= 1; x1 += 1; }
  if (y0 === y1) { y0 -= 1; y1 += 1; }
  const sx = (x) => L + ((x - x0) / (x1 - x0)) * (W - L - R);
  const sy = (y) => H - B - ((y - y0) / (y1 - y0)) * (H - T - B);
  svg.replaceChildren();
  svg.append(el("line", { x1: L, y1: H - B, x2: W - R, y2: H - B, class: "axis" }));
  svg.append(el("line", { x1: L, y1: T, x2: L, y2: H - B, class: "axis" }));
  for (const y of [y0, (y0 + y1) / 2, y1]) {
    svg.append(el("text", { x: L - 4, y: sy(y) + 4, "text-anchor": "end" }, fmt(y)));
  }
  for (const x of xTicks(xs, labels)) {
    svg.append(el("text", { x: sx(x), y: H - B + 14, "text-anchor": "middle", class: "tick" },
                  labels(x)));
  }
  if (xTitle) svg.append(el("text", { x: (L + W - R) / 2, y: H - B + 28, "text-anchor": "middle",
                                      class: "axis-title" }, xTitle));
  if (yTitle) svg.append(el("text", { x: 10, y: (T + H - B) / 2, "text-anchor": "middle",
                                      class: "axis-title",
                                      transform: `rotate(-90 10 ${(T + H - B) / 2})` }, yTitle));
  if (diagonal) {
    svg.append(el("line", { x1: sx(x0), y1: sy(x0), x2: sx(x1), y2: sy(x1), class: "axis",
                            "stroke-dasharray": "4 3" }));
  }
  series.forEach((s, i) => {
    const color = s.color || COLORS[i % COLORS.length];
    const shown = s.points.filter((p) => p[1] !== null);
    const d = shown
      .map((p, j) => (j ? "L" : "M") + sx(p[0]).toFixed(1) + " " + sy(p[1]).toFixed(1)).join(" ");
    // every other series dashed, so that two equal series both show
    if (d) svg.append(el("path", { d, fill: "none", stroke: color, "stroke-width": 2,
                                   "stroke-dasharray": i % 2 ? "6 4" : "none",
                                   class: "series", "data-name": s.name }));
    // a lone point draws no line: mark it, whatever the chart's dots
    if (dots || shown.length === 1) for (const p of shown) {
      svg.append(el("circle", { cx: sx(p[0]), cy: sy(p[1]), r: 3, fill: color }));
    }
    svg.append(el("rect", { x: L + 8 + i * 110, y: H - 14, width: 10, height: 10, fill: color }));
    svg.append(el("text", { x: L + 22 + i * 110, y: H - 5 }, s.name));
  });
}

function barChart(svg, bars, { xTitle = "", yTitle = "" } = {}) {  // bars: [{name, value, label}]
  if (!bars.length || bars.every((b) => !b.value)) return empty(svg, "no decisions in this range");
  const W = 480, L = 90, top = Math.max(...bars.map((b) => b.value));
  const h = Math.min(28, 180 / bars.length);
  svg.replaceChildren();
  if (xTitle) svg.append(el("text", { x: (L + W - 120) / 2, y: 212, "text-anchor": "middle",
                                      class: "axis-title" }, xTitle));
  if (yTitle) svg.append(el("text", { x: 10, y: 100, "text-anchor": "middle", class: "axis-title",
                                      transform: "rotate(-90 10 100)" }, yTitle));
  bars.forEach((b, i) => {
    const y = 10 + i * h;
    svg.append(el("text", { x: L - 6, y: y + h * 0.65, "text-anchor": "end" }, b.name));
    svg.append(el("rect", { x: L, y: y + 2, height: h - 4, width: (b.value / top) * (W - L - 120),
                            fill: COLORS[i % COLORS.length], class: "bar" }));
    svg.append(el("text", { x: L + 6 + (b.value / top) * (W - L - 120), y: y + h * 0.65 }, b.label));
  });
}

function timeLabel(bucketSeconds) {
  return (t) => {
    const d = new Date(t);
    return bucketSeconds >= 86400 ? d.toISOString().slice(5, 10) : d.toISOString().slice(11, 16);
  };
}

async function loadPolicies() {
  const archived = document.getElementById("show-archived").checked;
  const policies = await allPages("/policies?limit=100" + (archived ? "&archived=true" : ""));
  const body = document.querySelector("#policies tbody");
  body.replaceChildren();
  for (const p of policies) {
    const row = document.createElement("tr");
    row.className = "policy" + (p.name === state.policy ? " selected" : "");
    row.dataset.name = p.name;
    const error = p.calibration ? p.calibration.calibration_error_after : null;
    for (const value of [p.name, p.algorithm, p.status, p.model_version, p.counts.decisions,
                         p.counts.rewards, fmt(error)]) {
      const cell = document.createElement("td");
      cell.textContent = value;
      row.append(cell);
    }
    row.addEventListener("click", () => selectPolicy(p.name));
    body.append(row);
  }
  if (!state.policy && policies.length) await selectPolicy(busiest(policies).name);
  document.body.dataset.policies = String(policies.length);
}

// the policy with the most recent decision (the first listed when none has any)
function busiest(policies) {
  const newest = (p) => (p.last_decision_at ? Date.parse(p.last_decision_at) : -Infinity);
  return policies.reduce((best, p) => (newest(p) > newest(best) ? p : best), policies[0]);
}

async function selectPolicy(name) {
  state.policy = name;
  document.querySelectorAll("#policies tbody tr").forEach((r) =>
    r.classList.toggle("selected", r.dataset.name === name));
  document.getElementById("policy-section").hidden = false;
  document.getElementById("policy-name").textContent = name;
  await showPolicy();
}

// one policy that cannot answer (unavailable, a stalled database) says so and leaves the rest
async function showPolicy() {
  if (!state.policy) return;
  try {
    await loadPolicy();
  } catch (error) {
    if (error.status !== 401) status(`cannot load policy ${state.policy}: ${error.message}`);
  }
}

async function loadPolicy() {
  const name = encodeURIComponent(state.policy);
  const [span, bucket] = document.getElementById("range").value.split(":");
  const from = new Date(Date.now() - Number(span) * 1000).toISOString();
  const [policy, stats, newest, pending, refits] = await Promise.all([
    api(`/policies/${name}`),
    api(`/policies/${name}/stats?bucket=${bucket}&from=${encodeURIComponent(from)}`),
    request(`/policies/${name}/versions?order=desc&limit=100`),
    api(`/policies/${name}/pending`),
    api(`/policies/${name}/refits?limit=20`).catch((error) => error),  // the rest still draws
  ]);
  state.current = policy.model_version;
  drawStats(stats);
  drawVersions([...newest.body].reverse(), newest.next !== null);
  drawPending(pending);
  drawRefits(refits);
  document.body.dataset.loaded = state.policy;
}

function drawStats(stats) {
  const t = (b) => Date.parse(b.start);
  const labels = timeLabel(stats.bucket_seconds);
  const used = stats.buckets.filter((b) => b.decisions > 0).length;
  document.getElementById("stats-note").textContent = used === 1
    ? "Every decision in range falls in one time bucket: a shorter range (per minute) shows more."
    : "";
  const time = stats.bucket_seconds >= 86400 ? "day (UTC)" : "time (UTC)";
  lineChart(document.getElementById("chart-decisions"), [
    { name: "decisions", points: stats.buckets.map((b) => [t(b), b.decisions]) },
    { name: "rewarded", points: stats.buckets.map((b) => [t(b), b.rewarded]) },
  ], { labels, yMin: 0, xTitle: time, yTitle: "per bucket" });
  lineChart(document.getElementById("chart-reward"), [
    { name: "this policy", points: stats.buckets.map((b) => [t(b), b.reward_mean]) },
    { name: "uniform", points: stats.buckets.map((b) => [t(b), uniformReward(b, stats.arms)]) },
  ], { labels, dots: true, xTitle: time, yTitle: "mean reward" });
  const totals = {};
  for (const b of stats.buckets) for (const [arm, c] of Object.entries(b.by_arm)) {
    totals[arm] = (totals[arm] || 0) + c.decisions;
  }
  const all = Object.values(totals).reduce((a, b) => a + b, 0);
  barChart(document.getElementById("chart-arms"), stats.arms.map((arm) => ({
    name: arm, value: totals[arm] || 0,
    label: all ? `${(100 * (totals[arm] || 0) / all).toFixed(1)}% (${totals[arm] || 0})` : "",
  })), { xTitle: "share of the decisions in range (count)", yTitle: "arm" });
}

// the uniform baseline of a bucket: the arms' mean rewards averaged (what picking arms at random
// would earn were each arm's reward the same whatever the context); null unless every one of
// the policy's arms was rewarded in the bucket (an arm it stopped playing has no mean there)
function uniformReward(bucket, arms) {
  const cells = arms.map((arm) => bucket.by_arm[arm]);
  if (!cells.length || cells.some((c) => !c || !c.rewarded)) return null;
  return cells.reduce((sum, c) => sum + c.reward_sum / c.rewarded, 0) / cells.length;
}

function drawReliability(version) {
  const svg = document.getElementById("chart-reliability");
  document.getElementById("reliability-version").textContent = version ? version.version : "–";
  const r = version && version.metrics.reliability;
  if (!r) return empty(svg, "no refit with a reliability curve yet");
  const series = [];
  if (r.expected) {  // continuous rewards: observed share of PIT values below each level
    for (const kind of ["raw", "serving", "candidate"]) {
      series.push({ name: kind === "serving" ? "before" : kind === "candidate" ? "after" : kind,
                    points: r.expected.map((p, i) => [p, r[kind][i]]) });
    }
  } else {  // 0/1 rewards: observed frequency per forecast-probability bin
    for (const kind of ["raw", "serving", "candidate"]) {
      series.push({ name: kind === "serving" ? "before" : kind === "candidate" ? "after" : kind,
                    points: r[kind].forecast.map((p, i) => [p, r[kind].observed[i]]) });
    }
  }
  lineChart(svg, series, { yMin: 0, yMax: 1, diagonal: true, dots: true,
                           xTitle: r.expected ? "forecast quantile level" : "forecast probability",
                           yTitle: r.expected ? "observed share below" : "observed frequency" });
}

function drawVersions(versions, more) {
  document.getElementById("versions-note").textContent = more
    ? `the newest ${versions.length} versions (older ones: GET /policies/${state.policy}/versions)`
    : "";
  const refits = versions.filter((v) => v.metrics && v.metrics.calibration_error_after !== undefined);
  lineChart(document.getElementById("chart-calibration"), [
    { name: "before", points: refits.map((v) => [v.version, v.metrics.calibration_error_before]) },
    { name: "after", points: refits.map((v) => [v.version, v.metrics.calibration_error_after]) },
  ], { labels: (x) => "v" + x, yMin: 0, dots: true, xTitle: "version (refits)",
       yTitle: "calibration error" });
  drawReliability(refits.length ? refits[refits.length - 1] : null);
  const body = document.querySelector("#versions tbody");
  body.replaceChildren();
  for (const v of [...versions].reverse()) {
    const row = document.createElement("tr");
    row.dataset.version = v.version;
    const cells = [v.version + (v.version === state.current ? " (serving)" : ""), v.reason,
                   v.created_at.slice(0, 19).replace("T", " "), v.log_position,
                   fmt(v.metrics.calibration_error_before), fmt(v.metrics.calibration_error_after)];
    for (const value of cells) {
      const cell = document.createElement("td");
      cell.textContent = value;
      row.append(cell);
    }
    const action = document.createElement("td");
    if (v.metrics.reliability) {
      row.classList.add("policy");
      row.addEventListener("click", () => drawReliability(v));
    }
    if (v.version !== state.current) {
      const button = document.createElement("button");
      button.className = "rollback";
      button.type = "button";
      button.textContent = "Roll back to v" + v.version;
      button.addEventListener("click", (event) => { event.stopPropagation(); rollback(v.version); });
      action.append(button);
    }
    row.append(action);
    body.append(row);
  }
}

function drawRefits(attempts) {
  const body = document.querySelector("#refits tbody");
  body.replaceChildren();
  if (attempts instanceof Error || !attempts.length) {
    const row = document.createElement("tr");
    const cell = document.createElement("td");
    cell.colSpan = 6;
    cell.textContent = attempts instanceof Error
      ? `the refit attempts cannot be read now: ${attempts.message}`
      : "none yet: a refit needs logged rewards (POST /policies/{name}/refit)";
    row.append(cell);
    body.append(row);
    return;
  }
  for (const a of attempts) {
    const row = document.createElement("tr");
    row.className = a.accepted ? "accepted" : "rejected";
    const cells = [a.created_at.slice(0, 19).replace("T", " "), a.accepted ? "accepted" : "rejected",
                   "v" + a.model_version, fmt(a.calibration_error_before),
                   fmt(a.calibration_error_candidate), a.log_position];
    for (const value of cells) {
      const cell = document.createElement("td");
      cell.textContent = value;
      row.append(cell);
    }
    body.append(row);
  }
}

async function rollback(version) {
  if (!confirm(`Roll ${state.policy} back to version ${version}? (a new version; history is kept)`)) return;
  try {
    const policy = await api(`/policies/${encodeURIComponent(state.policy)}/rollback`,
                             { method: "POST", body: JSON.stringify({ version }) });
    status(`${state.policy} now serves version ${policy.model_version} (from ${version})`);
  } catch (error) {
    status(`rollback refused: ${error.message}`);
  }
  try {
    await loadPolicies();
  } catch (error) {
    if (error.status !== 401) status("cannot load the policies: " + error.message);
  }
  await showPolicy();
}

function drawPending(p) {
  const list = document.getElementById("pending");
  list.replaceChildren();
  const rows = p.window_seconds === null
    ? [["window", "none: every reward is learned when it arrives"]]
    : [["window", `${p.window_seconds} s`], ["open", p.open], ["overdue", p.overdue],
       ["oldest open decision", p.oldest_open_decision_at || "–"], ["next close", p.next_close_at || "–"]];
  for (const [term, value] of rows) {
    const dt = document.createElement("dt"); dt.textContent = term;
    const dd = document.createElement("dd"); dd.textContent = value;
    list.append(dt, dd);
  }
}

async function loadInventory() {
  const note = document.getElementById("inventory-note");
  let rows;
  try {
    rows = await api("/inventory/kpis?by_day=true");
  } catch (error) {
    note.textContent = error.status === 501 ? "The inventory extra is not installed: " + error.message
                                            : "Inventory KPIs unavailable: " + error.message;
    return;
  }
  note.textContent = rows.length ? "" : "No sales outcomes logged yet.";
  const planners = [...new Set(rows.map((r) => r.planner))];
  const t = (r) => Date.parse(r.day);
  const series = (field) => planners.map((planner) => ({
    name: planner,
    points: rows.filter((r) => r.planner === planner).map((r) => [t(r), r[field]]),
  }));
  const labels = timeLabel(86400);
  const day = "day (UTC)";
  lineChart(document.getElementById("chart-waste"), series("waste_percent"),
            { labels, yMin: 0, xTitle: day, yTitle: "waste %" });
  lineChart(document.getElementById("chart-stockout"), series("stockout_percent"),
            { labels, yMin: 0, xTitle: day, yTitle: "stock-out %" });
  lineChart(document.getElementById("chart-inventory-reward"), series("reward"),
            { labels, xTitle: day, yTitle: "reward (units)" });
  document.body.dataset.inventory = String(rows.length);
}

async function loadAll() {
  status("");
  try {
    await loadPolicies();
  } catch (error) {
    if (error.status !== 401) status("cannot load the policies: " + error.message);
    if (error.status === 401) return;
  }
  try {
    await loadInventory();
  } catch (error) {
    if (error.status !== 401) status("cannot load the inventory KPIs: " + error.message);
  }
}

document.getElementById("key-form").addEventListener("submit", (event) => {
  event.preventDefault();
  sessionStorage.setItem("caldec-key", document.getElementById("key").value.trim());
  loadAll();
});
document.getElementById("show-archived").addEventListener("change", () => loadAll());
document.getElementById("range").addEventListener("change", showPolicy);
document.getElementById("refresh").addEventListener("click", () => loadAll());
document.getElementById("key").value = key();
document.getElementById("key-form").hidden = !key();  // open mode needs none; a 401 shows it
loadAll();
