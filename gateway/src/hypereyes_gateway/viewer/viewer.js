// The run viewer: ask with an image and draw the run's typed events as they come
// (hypereyes_orchestrator.events): each turn's reasoning, every grounded box over its
// image, each crop with its results, the queries with theirs, the answer and the cost.
// It talks to the gateway's own API with the key kept in this browser's local storage.

const KEY = "hypereyes.apiKey";
const COLOURS = ["#d7263d", "#1b998b", "#2e86de", "#f46036", "#8e44ad", "#c5a000", "#e84393", "#2d3436"];
const $ = (id) => document.getElementById(id);

let run = null; // the run on screen: its id, the events drawn, the way to stop following it
let session = null; // the session of the last run, for a follow-up
let picked = null; // the image file picked, dropped or pasted
let refused = null; // the name of a file just refused as no image: the next Ask says so

// ---------------------------------------------------------------- the API

function apiKey() {
  return localStorage.getItem(KEY) || "";
}

function api(path, init = {}) {
  const headers = new Headers(init.headers || {});
  headers.set("Authorization", `Bearer ${apiKey()}`);
  return fetch(path, { ...init, headers });
}

// The API's error in words: its message, and when to try again where it says.
async function problem(response) {
  let message = `the gateway answered ${response.status}`;
  try {
    const body = await response.json();
    message = body.error?.message || message;
  } catch {
    // not JSON: keep the status
  }
  if (response.status === 401) message = `The API key was refused: ${message}`;
  const retry = response.headers.get("Retry-After");
  if (retry) message += ` (try again in ${retry} s)`;
  return message;
}

class CutOff extends Error {}
class Dropped extends Error {} // the connection failed (a fetch or a read), not the drawing

// Server-Sent Events from a fetch response: {type, id, data} for each event.
async function* events(response) {
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  try {
    yield* frames(reader);
  } finally {
    reader.cancel().catch(() => {}); // a run left for another: its connection is closed
  }
}

async function* frames(reader) {
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read().catch((error) => {
      throw new Dropped(error.message);
    });
    if (done) return;
    buffer += value;
    let end;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      const event = { type: "message", id: null, data: [] };
      for (const line of block.split("\n")) {
        if (!line || line.startsWith(":")) continue; // a keep-alive comment
        const colon = line.indexOf(":");
        const name = colon < 0 ? line : line.slice(0, colon);
        const text = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
        if (name === "event") event.type = text;
        else if (name === "id") event.id = text;
        else if (name === "data") event.data.push(text);
      }
      if (event.data.length) yield { ...event, data: JSON.parse(event.data.join("\n")) };
    }
  }
}

// ---------------------------------------------------------------- following a run

function newRun(id, stop = new AbortController(), question = null) {
  run?.stop.abort();
  forgetImages();
  run = { id, last: null, seen: new Set(), stop, turns: new Map(), cached: null, ended: false };
  history.replaceState(null, "", `#run=${encodeURIComponent(id)}`);
  for (const part of ["error", "answer", "cost", "asked", "downloads"]) $(part).hidden = true;
  if (question !== null) shown(question);
  $("turns").replaceChildren();
  $("cancel").disabled = false;
  if (matchMedia("(max-width: 50rem)").matches) $("run").scrollIntoView(); // a phone: the form is above
  return run;
}

// Read one stream to its end: true once the run finished.
async function read(current, response) {
  for await (const event of events(response)) {
    if (current !== run) return true; // another run took the screen
    if (event.type === "run.queued") {
      status(`queued as ${event.data.id}`);
      continue;
    }
    if (event.type === "stream.error") throw new CutOff(event.data.message);
    if (event.id) {
      if (current.seen.has(event.id)) continue; // never drawn twice
      current.seen.add(event.id);
      current.last = event.id;
    }
    draw(event);
    if (event.type === "run.finished") return true;
  }
  return false;
}

// Follow the run to its end, resuming after the last event drawn whenever the connection
// drops (`Last-Event-ID`), with a growing pause; `response`: a stream already open.
async function follow(current, response = null) {
  for (let tries = 0; ; tries += 1) {
    let pause = Math.min(8000, 250 * 2 ** tries);
    try {
      if (response === null) {
        const headers = current.last ? { "Last-Event-ID": current.last } : {};
        response = await api(`/v1/runs/${encodeURIComponent(current.id)}/events`, {
          headers,
          signal: current.stop.signal,
        }).catch((error) => {
          throw new Dropped(error.message);
        });
      }
      if (response.ok && (await read(current, response))) return;
      if (!response.ok) {
        const message = await problem(response);
        if (response.status < 500 && response.status !== 429) return failed(message);
        pause = Math.max(pause, 1000 * Number(response.headers.get("Retry-After") || 0));
      }
    } catch (error) {
      if (current.stop.signal.aborted) return;
      if (!(error instanceof CutOff || error instanceof Dropped)) throw error;
    }
    if (current !== run) return;
    response = null;
    status(`connection lost; resuming after event ${current.last || "0"}…`);
    await new Promise((resolve) => setTimeout(resolve, pause));
  }
}

// The question the run on screen answers, above it.
function shown(question) {
  $("asked").textContent = question;
  $("asked").hidden = !question;
}

async function ask(submit) {
  submit.preventDefault();
  $("error").hidden = true; // what went wrong before is not this ask's
  if (!apiKey()) return failed("Enter an API key first (it stays in this browser).");
  const question = $("question").value.trim();
  if (!question) return failed("Type a question.");
  if (refused !== null) {
    // Never a text-only question by surprise: once told, a second Ask asks it so.
    const name = refused;
    refused = null;
    return failed(`${name} is not an image, so none is attached: Ask again to ask without an image, or choose an image.`);
  }
  const options = { stream: true };
  for (const [id, name] of [["max-turns", "max_turns"], ["max-tool-calls", "max_tool_calls"], ["timeout-s", "timeout_s"]]) {
    if ($(id).value !== "") options[name] = Number($(id).value);
  }
  const followUp = $("follow-up").checked && session !== null;
  const url = $("image-url").value.trim();
  let init;
  if (picked !== null) {
    const form = new FormData();
    form.append("question", question);
    form.append("image", picked, picked.name || "pasted-image");
    form.append("options", JSON.stringify(options));
    if (followUp) form.append("session_id", session);
    init = { body: form, headers: {} };
  } else {
    const body = { question, options, images: url ? [{ url }] : [] };
    if (followUp) body.session_id = session;
    init = { body: JSON.stringify(body), headers: { "Content-Type": "application/json" } };
  }
  init.headers.Accept = "text/event-stream";
  busy(true);
  status("asking…");
  const stop = new AbortController();
  try {
    const response = await api("/v1/ask", { method: "POST", ...init, signal: stop.signal });
    if (!response.ok) return failed(await problem(response));
    const current = newRun(response.headers.get("X-Run-Id"), stop, question);
    unpick(); // the image is the session's now: a follow-up asks about it again
    await follow(current, response);
  } catch (error) {
    if (!stop.signal.aborted) failed(`The gateway can't be reached (${error.message}).`);
  } finally {
    busy(false);
    recent();
  }
}

async function open(id) {
  $("error").hidden = true;
  if (!apiKey()) return failed("Enter an API key first (it stays in this browser).");
  const current = newRun(id);
  status(`opening ${id}…`);
  api(`/v1/runs/${encodeURIComponent(id)}`, { signal: current.stop.signal })
    .then((response) => (response.ok ? response.json() : null))
    .then((found) => found && current === run && shown(found.question || ""))
    .catch(() => {}); // the run's events say what went wrong, if anything did
  busy(true); // one run at a time on screen, as when it was asked here
  try {
    await follow(current);
  } catch (error) {
    failed(`The gateway can't be reached (${error.message}).`);
  } finally {
    if (current === run) busy(false);
  }
}

async function cancel() {
  if (run === null) return;
  $("cancel").disabled = true;
  const response = await api(`/v1/runs/${encodeURIComponent(run.id)}/cancel`, { method: "POST" });
  if (!response.ok) failed(await problem(response));
  else if (!run.ended) status("cancelling…");
}

// ---------------------------------------------------------------- drawing the events

function draw(event) {
  const data = event.data;
  switch (event.type) {
    case "run.started":
      status(`running on ${data.worker}` + (data.attempt > 1 ? ` (attempt ${data.attempt}: resumed from turn ${data.turn + 1})` : ""));
      break;
    case "turn.started":
      turn(data.turn);
      break;
    case "model.output":
      output(data);
      break;
    case "tool.started":
      toolStarted(data);
      break;
    case "tool.finished":
      toolFinished(data);
      break;
    case "answer":
      answer(data.answer);
      break;
    case "error":
      failed(`The run ${data.status === "timeout" ? "timed out" : "failed"}: ${data.message}`);
      break;
    case "run.finished":
      finished(data);
      break;
  }
}

// An element; `style` is an object of properties, set through the CSSOM, which the page's
// Content-Security-Policy allows (a `style` attribute it would refuse).
function el(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attributes)) {
    if (name === "style") {
      for (const [property, setting] of Object.entries(value)) node.style.setProperty(property, setting);
    } else if (value !== null && value !== undefined) {
      node.setAttribute(name, value);
    }
  }
  node.append(...children.filter((child) => child !== null && child !== undefined));
  return node;
}

function turn(number) {
  let found = run.turns.get(number);
  if (found === undefined) {
    const body = el("div", { class: "turn-body" });
    const item = el("li", { class: "turn", "data-turn": number }, el("h3", {}, `Turn ${number + 1}`), body);
    found = { body, calls: new Map() };
    run.turns.set(number, found);
    $("turns").append(item);
  }
  return found;
}

function output(data) {
  const body = turn(data.turn).body;
  const tokens = `${data.prompt_tokens} prompt · ${data.completion_tokens} completion` +
    (data.cached_prompt_tokens != null ? ` · ${data.cached_prompt_tokens} cached` : "");
  if (data.cached_prompt_tokens != null) run.cached = (run.cached || 0) + data.cached_prompt_tokens;
  body.append(el("p", { class: "tokens" }, tokens));
  if (data.reason) body.append(el("blockquote", { class: "reason" }, data.reason));
  if (data.kind === "malformed") {
    body.append(el("p", { class: "failed" }, `The output could not be read: ${data.problems.join("; ")}`));
  }
  body.append(el("details", { class: "raw" }, el("summary", {}, "Model output as generated"), el("pre", {}, data.text)));
}

function toolStarted(data) {
  const call = { results: new Map(), node: el("section", { class: "call", "data-call": data.call, "data-tool": data.name }) };
  turn(data.turn).calls.set(data.call, call);
  turn(data.turn).body.append(call.node);
  call.node.append(el("h4", {}, data.name + (data.image_id ? ` on ${data.image_id}` : "")));
  if (data.error) {
    call.node.append(el("p", { class: "failed" }, data.error));
    return;
  }
  if (data.queries) {
    const list = el("ul", { class: "queries" });
    for (const query of data.queries) {
      const results = pending();
      call.results.set(query, results);
      list.append(el("li", { class: "query", "data-query": query }, el("q", {}, query), results));
    }
    call.node.append(list);
    return;
  }
  const regions = data.regions || [];
  call.node.append(figure(data.image_id, regions));
  const crops = el("ol", { class: "crops" });
  if (regions.length === 0) {
    const results = pending();
    call.results.set(data.image_id, results);
    crops.append(el("li", { class: "crop" }, el("p", {}, `the whole of ${data.image_id}`), results));
  }
  regions.forEach((region, index) => {
    const colour = COLOURS[index % COLOURS.length];
    const item = el("li", { class: "crop", "data-image-id": region.image_id, style: { "--colour": colour } });
    item.append(el("p", { class: "label" }, region.image_id));
    if (region.error) {
      item.classList.add("not-cut");
      item.append(el("p", { class: "failed" }, `not cut: ${region.error}`));
    } else {
      item.append(image(region.image_id, "thumb", `crop ${region.image_id}`));
      const results = pending();
      call.results.set(region.image_id, results);
      item.append(results);
    }
    crops.append(item);
  });
  call.node.append(crops);
}

// The searched image with every box of the call over it, each labelled with its new id.
function figure(imageId, regions) {
  const frame = el("div", { class: "frame" }, image(imageId, "source", `${imageId}, with the regions grounded`));
  regions.forEach((region, index) => {
    if (!region.box || region.error) return; // not cut: its crop says why
    const [x1, y1, x2, y2] = region.box;
    const style = {
      "--colour": COLOURS[index % COLOURS.length],
      left: `${x1 * 100}%`,
      top: `${y1 * 100}%`,
      width: `${(x2 - x1) * 100}%`,
      height: `${(y2 - y1) * 100}%`,
    };
    frame.append(el("div", { class: "box", style, "data-image-id": region.image_id }, el("span", {}, region.image_id)));
  });
  return el("figure", {}, frame);
}

function pending() {
  return el("ul", { class: "results pending" }, el("li", {}, "searching…"));
}

function toolFinished(data) {
  const call = turn(data.turn).calls.get(data.call);
  if (call === undefined) return;
  for (const search of data.searches) {
    const list = call.results.get(search.target);
    if (list === undefined) continue;
    list.classList.remove("pending");
    list.replaceChildren();
    if (search.error) {
      list.append(el("li", { class: "failed" }, `search failed: ${search.error}`));
      continue;
    }
    if (search.results.length === 0) list.append(el("li", {}, "nothing found"));
    for (const item of search.results) list.append(result(item));
    if (search.cached) list.append(el("li", { class: "cached" }, "from the cache"));
  }
  call.node.append(el("p", { class: "ms" }, `searched in ${(data.ms / 1000).toFixed(2)} s`));
}

function result(item) {
  const safe = /^https?:\/\//i.test(item.url);
  const title = safe
    ? el("a", { href: item.url, target: "_blank", rel: "noopener noreferrer" }, item.title)
    : el("span", {}, item.title);
  return el("li", { class: "result" }, title, el("span", { class: "score" }, item.score.toFixed(2)),
    el("p", {}, item.content.length > 240 ? `${item.content.slice(0, 240)}…` : item.content));
}

function answer(text) {
  $("answer").replaceChildren(el("h2", {}, "Answer"), el("p", {}, text));
  $("answer").hidden = false;
}

function finished(data) {
  run.ended = true;
  $("cancel").disabled = true;
  if (data.session_id) {
    session = data.session_id;
    $("follow-up-label").hidden = false;
  }
  if (data.question && $("asked").hidden) shown(data.question);
  if (data.answer && $("answer").hidden) answer(data.answer);
  if (data.error && data.status !== "cancelled" && $("error").hidden) failed(data.error);
  status(`finished: ${data.status}`);
  const usage = data.usage || {};
  const latency = data.latency_ms || {};
  const ms = (value) => (value === undefined ? "—" : `${Math.round(value)} ms`);
  const fields = [
    ["status", "Status", data.status],
    ["prompt_tokens", "Prompt tokens", usage.prompt_tokens],
    ["completion_tokens", "Completion tokens", usage.completion_tokens],
    ["cached_tokens", "Cached tokens", run.cached ?? "—"],
    ["tool_rounds", "Tool rounds (t_c)", data.tool_rounds],
    ["tool_invocations", "Invocations (t_s)", data.tool_invocations],
    ["queue", "Queue", ms(latency.queue)],
    ["policy", "Policy", ms(latency.policy)],
    ["tools", "Tools", ms(latency.tools)],
    ["overhead", "Overhead", ms(latency.overhead)],
    ["total", "Total", ms(latency.total)],
  ];
  $("cost").replaceChildren(...fields.map(([name, label, value]) =>
    el("div", {}, el("dt", {}, label), el("dd", { "data-field": name }, String(value ?? "—")))));
  $("cost").hidden = false;
  $("downloads").hidden = false;
}

// The run as `GET /v1/runs/{id}?trajectory=true` has it, saved as a file (fetched with
// the key: a plain link could not send it).
async function download() {
  if (run === null) return;
  const id = run.id;
  const response = await api(`/v1/runs/${encodeURIComponent(id)}?trajectory=true`);
  if (!response.ok) return failed(await problem(response));
  const url = URL.createObjectURL(await response.blob());
  const link = el("a", { href: url, download: `${id}.json` });
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}

// ---------------------------------------------------------------- images of a run

let images = new Map(); // the run on screen's: img_N → the object URL of its bytes, once fetched

function image(imageId, kind, alt) {
  const node = el("img", { class: kind, alt, "data-image-id": imageId });
  if (!images.has(imageId)) images.set(imageId, fetchImage(run, imageId));
  images.get(imageId).then((url) => {
    if (url) node.src = url;
    else node.replaceWith(el("p", { class: "failed" }, `${imageId} can't be shown (expired?)`));
  });
  return node;
}

async function fetchImage(current, imageId) {
  const path = `/v1/runs/${encodeURIComponent(current.id)}/images/${imageId}`;
  try {
    const response = await api(path, { signal: current.stop.signal });
    return response.ok ? URL.createObjectURL(await response.blob()) : null;
  } catch {
    return null; // the run left the screen, or the connection failed
  }
}

// A new run on screen: the last one's images are let go.
function forgetImages() {
  const left = images;
  images = new Map();
  for (const url of left.values()) url.then((u) => u && URL.revokeObjectURL(u));
}

// ---------------------------------------------------------------- the page around it

function status(text) {
  $("status").textContent = text;
}

function failed(message) {
  $("error").textContent = message;
  $("error").hidden = false;
  $("cancel").disabled = true; // nothing left to cancel: it ended, or never started
  status("");
}

function busy(on) {
  $("ask").dataset.busy = on ? "yes" : "";
  $("ask").disabled = on || $("ask").dataset.tooLong === "yes";
}

function pick(file) {
  if (!file) return;
  if (!file.type.startsWith("image/")) {
    unpick();
    refused = file.name || "That file";
    return failed(`${refused} is not an image: nothing is attached.`);
  }
  refused = null;
  picked = file;
  $("image-url").value = "";
  const preview = $("preview");
  if (preview.src) URL.revokeObjectURL(preview.src);
  preview.src = URL.createObjectURL(file);
  preview.alt = `the image to ask about: ${file.name || "pasted"}`;
  preview.hidden = false;
}

function unpick() {
  picked = null;
  refused = null;
  $("image-file").value = "";
  $("image-url").value = "";
  $("preview").hidden = true;
}

async function recent() {
  if (!apiKey()) return;
  const response = await api("/v1/runs?limit=20");
  if (!response.ok) return;
  const { runs } = await response.json();
  $("recent").replaceChildren(...runs.map((item) => {
    const when = new Date(item.created_at * 1000).toLocaleString();
    const button = el("button", { type: "button", class: "link", "data-run-id": item.id }, item.question || item.id);
    button.addEventListener("click", () => open(item.id));
    return el("li", {}, button, el("span", { class: "meta" }, ` ${item.status} · ${when}`));
  }));
}

// The question's length against this gateway's limit, as it is typed: a question too
// long is said so here, and not asked, rather than refused after the submit.
function counted() {
  const limit = Number($("question").dataset.maxChars) || Infinity;
  const length = [...$("question").value.trim()].length; // characters, as the gateway counts
  const over = length > limit;
  $("question-length").textContent = over
    ? `${length.toLocaleString()} characters: this gateway takes at most ${limit.toLocaleString()}`
    : length > limit * 0.8 ? `${length.toLocaleString()} of ${limit.toLocaleString()} characters` : "";
  $("question-length").classList.toggle("failed", over);
  $("ask").dataset.tooLong = over ? "yes" : "";
  $("ask").disabled = over || $("ask").dataset.busy === "yes";
}

// A key is kept only once the gateway has accepted it (`GET /v1/models`: authenticated,
// and it costs nothing), so a mistyped one is told at once, not at the next ask.
async function saveKey(submit) {
  submit.preventDefault();
  const key = $("api-key").value.trim();
  const state = $("key-state");
  if (!key) {
    state.textContent = "enter a key first";
    return;
  }
  state.textContent = "checking the key…";
  let response;
  try {
    response = await fetch("/v1/models", { headers: { Authorization: `Bearer ${key}` } });
  } catch {
    state.textContent = "the gateway can't be reached: the key is not saved";
    return;
  }
  if (!response.ok) {
    state.textContent = `${await problem(response)} — it is not saved`;
    return;
  }
  localStorage.setItem(KEY, key);
  state.textContent = "accepted by the gateway, and saved in this browser";
  recent();
}

function start() {
  $("api-key").value = apiKey();
  $("key-form").addEventListener("submit", saveKey);
  $("ask-form").addEventListener("submit", ask);
  $("question").addEventListener("input", counted);
  $("cancel").addEventListener("click", cancel);
  $("refresh").addEventListener("click", recent);
  $("download").addEventListener("click", download);
  $("open-form").addEventListener("submit", (submit) => {
    submit.preventDefault();
    const id = $("run-id").value.trim();
    if (id) open(id);
  });
  $("image-file").addEventListener("change", () => pick($("image-file").files[0]));
  $("image-url").addEventListener("input", () => {
    if ($("image-url").value) {
      picked = null;
      $("image-file").value = "";
      $("preview").hidden = true;
    }
  });
  $("choose").addEventListener("click", () => $("image-file").click());
  const drop = $("drop");
  drop.addEventListener("dragover", (over) => {
    over.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (dropped) => {
    dropped.preventDefault();
    drop.classList.remove("over");
    pick(dropped.dataTransfer.files[0]);
  });
  document.addEventListener("paste", (paste) => {
    const file = [...(paste.clipboardData?.files || [])].find((f) => f.type.startsWith("image/"));
    if (file) pick(file);
  });
  recent();
  const opened = new URLSearchParams(location.hash.slice(1)).get("run");
  if (opened) open(opened); // a reload mid-run picks the run up where it is
}

start();
