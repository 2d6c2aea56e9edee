// The operator console: pushed state (JSON) and images (binary: 1 byte channel, then JPEG) over
// one WebSocket; controls are JSON POSTs carrying the token header when the console is exposed.
"use strict";
const CHANNELS = ["live", "decision"];
const $ = (id) => document.getElementById(id);
const urls = {};
let last = null;
// what this page received, for tests and bench/bench_console.py: images per channel, and per new
// transition the delay from the cell's transition to this page (s, one machine's clock) and its
// three parts: until the console's process read it, until the state was pushed, until this page had it
window.consoleStats = { images: { live: 0, decision: 0 }, latencies: [], latencyParts: [] };
let lastTransitionAt = 0;

const fragment = new URLSearchParams(location.hash.slice(1));
if (fragment.get("token")) { sessionStorage.setItem("console-token", fragment.get("token")); history.replaceState(null, "", location.pathname); }
$("token").value = sessionStorage.getItem("console-token") || "";
$("token").addEventListener("change", () => { sessionStorage.setItem("console-token", $("token").value); if (last) render(last); });

function fmt(v, digits) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits); }
function time(t) { return new Date(t * 1000).toLocaleTimeString(); }
function rows(table, items, cells, cls) {
  const body = $(table).querySelector("tbody");
  body.replaceChildren(...items.map((it) => {
    const tr = document.createElement("tr");
    if (cls) tr.className = cls(it);
    for (const c of cells(it)) { const td = document.createElement("td"); td.textContent = c; tr.append(td); }
    return tr;
  }));
}

function render(s) {
  for (const t of s.transitions) {   // the first message's transitions happened before this page: not timed
    if (t.at > lastTransitionAt) {
      if (last) {
        const now = Date.now() / 1000;
        window.consoleStats.latencies.push(now - t.at);
        window.consoleStats.latencyParts.push([t.seen - t.at, s.t - t.seen, now - s.t]);
      }
      lastTransitionAt = t.at;
    }
  }
  last = s;
  $("state").textContent = s.state; $("state").dataset.state = s.state;
  const c = s.controls || {};
  $("paused").hidden = !c.paused;
  $("access").textContent = s.token_required ? (($("token").value) ? "exposed: controls with your token" : "exposed: read-only (enter the token)") : "local";
  $("token-row").hidden = !s.token_required;
  for (const btn of document.querySelectorAll(".controls button")) {
    const why = (c.refusals || {})[btn.dataset.event];
    btn.disabled = Boolean(why) || (s.token_required && !$("token").value);
    btn.title = why || (btn.disabled ? "the console token is needed for controls" : "");
  }
  $("recovery").hidden = c.waiting_for !== "recovery";
  $("recovery-text").textContent = c.recovery_message || "";
  $("states").replaceChildren(...s.states.map((name) => {
    const li = document.createElement("li"); li.textContent = name; if (name === s.state) li.className = "current"; return li;
  }));
  $("next").textContent = Object.entries(s.next).map(([e, to]) => `${e} → ${to}`).join(", ") || "none (terminal)";
  rows("transitions", s.transitions.slice().reverse(), (t) => [time(t.at), t.from, t.event, t.to]);
  rows("cycles", s.table, (r) => [r.cycle, r.target || "-", r.true || "-", r.outcome + (r.second_look ? " +look" : ""),
    r.pointing_error_mm === null ? "-" : `${fmt(r.pointing_error_mm, 2)} mm`, fmt(r.motion_s, 2), fmt(r.compute_s, 2)]);
  rows("faults", s.faults, (f) => [time(f.at), f.cycle, f.why]);
  $("rec-cycle").textContent = s.recognitions.length ? s.recognitions[0].cycle : "-";
  rows("recognitions", s.recognitions, (r) => [r.index, r.class, fmt(r.posterior, 2), fmt(r.margin, 3),
    (r.highlight ? `${r.role}; ` : "") + (r.sure ? "sure" : `not sure: ${r.why_not}`) + (r.fused ? " (+size)" : ""),
    r.size, r.true_class || "-"], (r) => r.highlight ? "target" : (r.sure ? "" : "notsure"));
}

function showImage(buf) {
  const ch = CHANNELS[new Uint8Array(buf, 0, 1)[0]];
  window.consoleStats.images[ch] += 1;
  $(ch).onload = () => { $(`${ch}-info`).textContent = `#${window.consoleStats.images[ch]} received, ${$(ch).naturalWidth}×${$(ch).naturalHeight} at ${new Date().toLocaleTimeString()}`; };
  const url = URL.createObjectURL(new Blob([buf.slice(1)], { type: "image/jpeg" }));
  $(ch).src = url;
  if (urls[ch]) URL.revokeObjectURL(urls[ch]);
  urls[ch] = url;
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { $("link").textContent = "live"; };
  ws.onmessage = (m) => { if (typeof m.data === "string") { const s = JSON.parse(m.data); if (s.type === "state") render(s); } else showImage(m.data); };
  ws.onclose = () => { $("link").textContent = "disconnected: reconnecting…"; setTimeout(connect, 1000); };
}

for (const btn of document.querySelectorAll(".controls button")) {
  btn.addEventListener("click", async () => {
    const headers = { "Content-Type": "application/json" };
    if ($("token").value) headers["X-Console-Token"] = $("token").value;
    try {
      const r = await fetch(`/api/control/${btn.dataset.event}`, { method: "POST", headers, body: "{}" });
      const reply = await r.json();
      $("reply").textContent = reply.accepted ? `${reply.event}: accepted` : `${reply.event} refused: ${reply.reason}`;
    } catch (err) { $("reply").textContent = `${btn.dataset.event}: no answer (${err})`; }
  });
}
connect();
