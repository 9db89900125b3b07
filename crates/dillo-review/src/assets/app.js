// The review page: three views over the JSON routes of `dillo review`. No framework and nothing
// fetched from elsewhere; state lives in `ui`.
"use strict";

const ui = {
  view: "steps",
  episodes: [],
  step: null, // [episode_id, decision_index]
  steer: { episode: null, data: null, at: 0 },
  rate: { rater: "", item: null, agree: null, scores: [], focus: 0 },
};

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function status(msg) {
  $("status").textContent = msg || "";
}

async function api(path, options) {
  const r = await fetch(path, options);
  const body = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(body.error || `${r.status} ${r.statusText}`);
  return body;
}

function verdictBadge(positive, p) {
  if (positive === null || positive === undefined) return el("span", { class: "muted" }, "no verdict");
  const text = (positive ? "Positive" : "Negative") + (typeof p === "number" ? ` (p = ${p.toFixed(2)})` : "");
  return el("span", { class: "badge " + (positive ? "pos" : "neg") }, text);
}

function show(view) {
  ui.view = view;
  for (const v of ["steps", "steer", "rate"]) {
    $("view-" + v).classList.toggle("active", v === view);
    $("tab-" + v).classList.toggle("active", v === view);
  }
  status("");
  if (view === "steer" && ui.steer.episode === null) loadSteerList();
}

// ---- decision steps ----

function renderEpisodes() {
  const box = $("episodes");
  box.replaceChildren();
  for (const ep of ui.episodes) {
    const buttons = el("div", { class: "decisions" });
    for (const d of ep.decisions) {
      const current = ui.step && ui.step[0] === ep.episode_id && ui.step[1] === d;
      buttons.append(el("button", {
        class: current ? "current" : "",
        "data-episode": ep.episode_id,
        "data-decision": d,
        onclick: () => openStep(ep.episode_id, d),
      }, d));
    }
    box.append(el("div", { class: "episode" },
      el("b", {}, `episode ${ep.episode_id} ${ep.episode_success ? "✓ succeeds" : "✗ fails"}`),
      el("span", { class: "muted" }, `${ep.policy_id}, noise ${ep.obs_noise}`),
      buttons));
  }
}

function setFrame(img, url) {
  img.removeAttribute("src");
  img.alt = "rendering…";
  img.onerror = () => { img.alt = "no frame (see the status line)"; fetch(url).then((r) => r.json()).then((b) => status(b.error)).catch(() => {}); };
  img.src = url;
}

async function openStep(ep, d) {
  try {
    const v = await api(`/api/step/${ep}/${d}`);
    ui.step = [ep, d];
    $("step-title").textContent = `episode ${ep}, decision ${d} (env step ${v.env_step})`;
    $("step-facts").textContent =
      `${v.task} · ${v.policy_id} · noise ${v.obs_noise} · ${v.steps_executed} steps ran · chunk reward ${v.chunk_reward.toFixed(2)}` +
      ` · chunk ${v.chunk_success ? "reached success" : "no success"} · episode ${v.episode_success ? "succeeds" : "fails"} (${v.episode_length} steps)`;
    setFrame($("frame-before"), `/api/frame/step/${ep}/${d}/before`);
    setFrame($("frame-after"), `/api/frame/step/${ep}/${d}/after`);
    const said = $("said");
    said.replaceChildren();
    for (const s of v.said) {
      const chips = el("div", { class: "chips" });
      for (const c of s.slots) {
        const text = c.status === "missed" ? `${c.slot}: (${c.truth}) missed` :
          c.status === "wrong" ? `${c.slot}: ${c.said} ≠ ${c.truth}` : `${c.slot}: ${c.said}`;
        chips.append(el("span", { class: "chip " + c.status, title: c.status }, text));
      }
      said.append(el("div", { class: "card", "data-source": s.source },
        el("h3", {}, s.source.startsWith("teacher:") ? `teacher (${s.source.slice(8)})` : `method ${s.source}`),
        el("p", { class: "description" }, s.description || "(no description)"),
        el("p", {}, "Verdict: ", verdictBadge(s.positive, s.p_positive)),
        chips));
    }
    if (!v.said.length) said.append(el("p", { class: "muted" }, "Nothing was said of this step (no teacher annotation, no prediction)."));
    $("prev-step").disabled = v.previous === null;
    $("next-step").disabled = v.next === null;
    $("prev-step").onclick = () => v.previous !== null && openStep(ep, v.previous);
    $("next-step").onclick = () => v.next !== null && openStep(ep, v.next);
    renderEpisodes();
    status("");
  } catch (e) {
    status(e.message);
  }
}

// ---- steered episodes ----

async function loadSteerList() {
  try {
    const eps = await api("/api/steer");
    const sel = $("steer-episode");
    sel.replaceChildren(...eps.map((e) => el("option", { value: e }, e)));
    if (!eps.length) {
      $("steer-title").textContent = "no steering records (start with --steer-records)";
      return;
    }
    sel.onchange = () => openSteer(Number(sel.value), 0);
    openSteer(eps[0], 0);
  } catch (e) {
    status(e.message);
  }
}

async function openSteer(ep, at) {
  try {
    if (ui.steer.episode !== ep) {
      ui.steer.data = await api(`/api/steer/${ep}`);
      ui.steer.episode = ep;
      const s = $("scrubber");
      s.max = ui.steer.data.decisions.length - 1;
      s.oninput = () => showSteerDecision(Number(s.value));
    }
    showSteerDecision(at);
  } catch (e) {
    status(e.message);
  }
}

function showSteerDecision(i) {
  const data = ui.steer.data;
  i = Math.max(0, Math.min(i, data.decisions.length - 1));
  ui.steer.at = i;
  $("scrubber").value = i;
  const d = data.decisions[i];
  $("steer-title").textContent = `decision ${i + 1} of ${data.decisions.length} (env step ${d.step})`;
  $("steer-reason").textContent = `executed candidate ${d.chosen}: ${d.reason} · ${d.rounds} round(s) · judge ${d.judge_ms.toFixed(1)} ms`;
  const grid = $("steer-grid");
  grid.replaceChildren();
  const base = `/api/frame/steer/${data.episode}/${i}`;
  const before = el("img", { alt: "o_t" });
  grid.append(el("div", { class: "cand" }, before, el("p", {}, el("b", {}, "o_t, before the decision"))));
  setFrame(before, `${base}/before`);
  for (const c of d.candidates) {
    const img = el("img", { alt: `candidate ${c.index}` });
    grid.append(el("div", { class: "cand " + (c.chosen ? "chosen" : c.positive ? "" : "rejected"), "data-candidate": c.index },
      img,
      el("p", {}, el("b", {}, `candidate ${c.index}${c.chosen ? " (executed)" : ""}`), " round ", c.round, " ", verdictBadge(c.positive, c.p_positive)),
      el("p", { class: "muted" }, c.description || "not described")));
    setFrame(img, `${base}/${c.index}`);
  }
}

// ---- rating ----

async function startRating() {
  const rater = $("rater").value.trim();
  if (!rater) return status("type your name first");
  localStorage.setItem("dillo-rater", rater);
  ui.rate.rater = rater;
  await nextItem();
}

async function nextItem() {
  try {
    const n = await api(`/api/study/next?rater=${encodeURIComponent(ui.rate.rater)}`);
    $("progress").textContent = `${n.done} of ${n.total} rated · session ${n.session}`;
    ui.rate.item = n.item;
    $("rating").hidden = !n.item;
    $("rate-done").hidden = !!n.item;
    if (!n.item) return;
    const it = n.item;
    ui.rate.agree = null;
    ui.rate.scores = it.facts.map(() => null);
    ui.rate.focus = 0;
    setFrame($("rate-before"), `/api/frame/step/${it.episode_id}/${it.decision_index}/before`);
    setFrame($("rate-after"), `/api/frame/step/${it.episode_id}/${it.decision_index}/after`);
    $("rate-description").textContent = it.description;
    const v = $("rate-verdict");
    v.textContent = it.positive ? "Positive: this chunk helps the task" : "Negative: this chunk does not help";
    v.className = "badge " + (it.positive ? "pos" : "neg");
    renderRating();
    status("");
  } catch (e) {
    status(e.message);
  }
}

function renderRating() {
  const it = ui.rate.item;
  $("agree").classList.toggle("picked", ui.rate.agree === true);
  $("disagree").classList.toggle("picked", ui.rate.agree === false);
  const ol = $("facts");
  ol.replaceChildren();
  it.facts.forEach(([slot, label], i) => {
    const li = el("li", { class: "fact" + (i === ui.rate.focus ? " focus" : ""), "data-i": i }, `${slot}: ${label}`);
    for (const [score, text] of [[0, "0"], [0.5, "0.5"], [1, "1"]]) {
      li.append(el("button", {
        class: ui.rate.scores[i] === score ? "picked" : "",
        "data-score": score,
        onclick: () => { ui.rate.scores[i] = score; ui.rate.focus = i; renderRating(); },
      }, text));
    }
    ol.append(li);
  });
  if (!it.facts.length) ol.append(el("li", { class: "muted" }, "no atomic fact to score in this description"));
  $("submit-rating").disabled = !(ui.rate.agree !== null && ui.rate.scores.every((s) => s !== null));
}

async function submitRating() {
  if ($("submit-rating").disabled) return;
  try {
    await api("/api/study/rating", {
      method: "POST",
      headers: { "content-type": "application/json" },
      body: JSON.stringify({
        rater: ui.rate.rater,
        item_id: ui.rate.item.item_id,
        verdict_agree: ui.rate.agree,
        fact_scores: ui.rate.scores,
      }),
    });
    await nextItem();
  } catch (e) {
    status("not saved: " + e.message);
  }
}

// ---- keys ----

function onKey(ev) {
  if (ev.target.tagName === "INPUT" && ev.target.type !== "range") {
    if (ev.key === "Enter" && ev.target.id === "rater") startRating();
    return;
  }
  if (ui.view === "steps" && ui.step) {
    if (ev.key === "ArrowRight" || ev.key === "j") $("next-step").click();
    if (ev.key === "ArrowLeft" || ev.key === "k") $("prev-step").click();
  } else if (ui.view === "steer" && ui.steer.data) {
    if (ev.key === "ArrowRight" || ev.key === "j") { ev.preventDefault(); showSteerDecision(ui.steer.at + 1); }
    if (ev.key === "ArrowLeft" || ev.key === "k") { ev.preventDefault(); showSteerDecision(ui.steer.at - 1); }
  } else if (ui.view === "rate" && ui.rate.item) {
    const n = ui.rate.item.facts.length;
    const scores = { z: 0, x: 0.5, c: 1 };
    if (ev.key === "a") ui.rate.agree = true;
    else if (ev.key === "d") ui.rate.agree = false;
    else if (ev.key === "ArrowDown" && n) { ev.preventDefault(); ui.rate.focus = Math.min(n - 1, ui.rate.focus + 1); }
    else if (ev.key === "ArrowUp" && n) { ev.preventDefault(); ui.rate.focus = Math.max(0, ui.rate.focus - 1); }
    else if (ev.key in scores && n) {
      ui.rate.scores[ui.rate.focus] = scores[ev.key];
      ui.rate.focus = Math.min(n - 1, ui.rate.focus + 1);
    } else if (ev.key === "Enter") return submitRating();
    else return;
    renderRating();
  }
}

// The view a link names (`#steer`, `#rate`), where this review has it.
function viewOfHash() {
  const info = ui.info || {};
  if (location.hash === "#rate" && info.study) return "rate";
  if (location.hash === "#steer" && info.steered_episodes) return "steer";
  return "steps";
}

async function init() {
  for (const v of ["steps", "steer", "rate"]) $("tab-" + v).onclick = () => { location.hash = v === "steps" ? "" : v; show(v); };
  window.addEventListener("hashchange", () => show(viewOfHash()));
  $("start-rating").onclick = startRating;
  $("agree").onclick = () => { ui.rate.agree = true; renderRating(); };
  $("disagree").onclick = () => { ui.rate.agree = false; renderRating(); };
  $("submit-rating").onclick = submitRating;
  $("rater").value = localStorage.getItem("dillo-rater") || "";
  document.addEventListener("keydown", onKey);
  try {
    const info = await api("/api/info");
    $("subtitle").textContent = `${info.task} · ${info.dataset} · ${info.decision_steps} decision steps · teacher ${info.teacher || "none"} · methods ${info.methods.join(", ") || "none"}`;
    $("tab-steer").disabled = !info.steered_episodes;
    $("tab-rate").disabled = !info.study;
    ui.episodes = await api("/api/episodes");
    renderEpisodes();
    ui.info = info;
    show(viewOfHash());
    if (ui.episodes.length) openStep(ui.episodes[0].episode_id, ui.episodes[0].decisions[0]);
  } catch (e) {
    status(e.message);
  }
}

document.addEventListener("DOMContentLoaded", init);
