// The labelling page: shows the pair at the head of the labeller's queue, takes an
// answer by key or button, and moves to the next (already loaded) pair at once while
// the answer travels to the server through the Outbox.
//
// window.preflabStats exposes what the page measured (the browser test reads it):
// switchMs is, per answer, the time from the keypress (event timestamp) to both clips
// of the next pair firing "playing".
//
// Where the experiment asks how much better, the key map's left/right entries carry a
// strength ("much", "slightly") that goes with the answer. The playback speed is one
// rate for both clips of every pair, kept in localStorage (per labeller) across pairs
// and reloads.

import { Api, ApiError } from "./api.js";
import { Outbox } from "./outbox.js";
import { PairPlayer } from "./player.js";

const QUEUE_N = 3;          // the pair on screen and two more loading behind it
const EMPTY_POLL_MS = 4000; // how often an empty queue asks again
const CLOSED_POLL_MS = 15000; // how often a paused (or unknown) experiment asks again
const KEEP_HISTORY = 20;    // answers that can be undone, newest last

const CHOICE_TEXT = { left: "Left is better", right: "Right is better", equal: "Equal", cant_tell: "Can't tell", skip: "Skipped" };
const STRENGTH_TEXT = { much: "much better", slightly: "slightly better" };

const root = document.getElementById("label-app");
// The key map (app/contract/keys.py), rendered into the page by label.html: per action
// (a choice, or a PAGE_ACTIONS name) its keys as aria-keyshortcuts writes them
// ("ArrowUp", "E", "Space", "Control+Z", "Shift+ArrowLeft"), the key shown on its
// button, its label and, for an answer where the experiment asks, its strength.
const KEY_MAP = JSON.parse(root.dataset.keys);
const KEY_ACTIONS = keyLookup(KEY_MAP);
const SKIP = KEY_MAP.find((k) => k.action === "skip");
// The playback speeds the slower/faster keys step through, and the normal one.
const RATES = JSON.parse(root.dataset.rates);
const experimentId = Number(root.dataset.experimentId);
const labellerId = Number(root.dataset.labellerId);
const csrf = document.querySelector('meta[name="csrf-token"]').content;
const api = new Api(root.dataset.apiBase, csrf);
const RATE_KEY = `preflab:rate:v1:${labellerId}`;
// A study participant's link (/s/<slug>): where the page goes once their quota is met.
const studyUrl = root.dataset.studyUrl || null;

const el = {
  stage: document.getElementById("stage"),
  stageMessage: document.getElementById("stage-message"),
  today: document.getElementById("labelled-today"),
  remaining: document.getElementById("queue-remaining") || document.getElementById("quota-remaining"),
  saveState: document.getElementById("save-state"),
  notice: document.getElementById("notice"),
  toggle: document.getElementById("btn-toggle"),
  replay: document.getElementById("btn-replay"),
  undo: document.getElementById("btn-undo"),
  slower: document.getElementById("btn-slower"),
  faster: document.getElementById("btn-faster"),
  speed: document.getElementById("speed"),
  help: document.getElementById("help"),
  helpButton: document.getElementById("btn-help"),
  answers: Array.from(document.querySelectorAll("button[data-choice]")),
};

const stats = {
  switchMs: [],         // keypress -> both next clips "playing", one entry per answer
  firstFrameMs: [],     // keypress -> both next clips presented a frame
  lastSwitchMs: null,
  undoMs: [],           // undo -> the undone pair playing again
  initialMs: null,      // page navigation start -> first pair playing
  driftCorrections: 0,  // seeks that pulled the right clip back in step with the left
  answers: 0,
  undos: 0,
  rate: 1,              // the playback rate of both clips
  state: "loading",     // loading | playing | empty | error | offline
  current: null,        // snapshot of the pair on screen
  outbox: null,
  errors: [],
};
window.preflabStats = stats;

let current = null;     // PairPlayer on screen
let previous = null;    // the PairPlayer answered last, kept loaded for undo
let ahead = [];         // PairPlayers loaded and waiting, in queue order
let history = [];       // [{ref, assignment, choice}] answers this tab can undo
// Comparisons answered in this tab (and not undone). A queue reply that left the server
// before an answer landed still lists that pair as open; it must not come back.
const answered = new Set();
let pendingSwitch = null; // {t0, kind} while waiting for the next pair to play
let pollTimer = 0;
let refilling = null;
let refillAgain = false;
let signedOut = false;
let lastRefillFailed = false;
let closedDetail = null; // why the server hands out nothing (experiment paused or gone), while it does
let rate = savedRate();   // both clips of every pair play at this rate

const outbox = new Outbox(api, experimentId, `preflab:outbox:v1:${labellerId}:${experimentId}`, onOutboxChange);
// Answers left unsent by an earlier visit count as answered here too.
for (const c of outbox.answeredComparisons()) answered.add(c);

// ---------------------------------------------------------------- the queue

function onPage(comparisonId) {
  if (current && current.assignment.comparison_id === comparisonId) return true;
  return ahead.some((p) => p.assignment.comparison_id === comparisonId);
}

function makePlayer(assignment) {
  return new PairPlayer(assignment, el.stage, {
    onBothPlaying,
    onError: onClipError,
    onSlow: onClipSlow,
    onDrift: () => (stats.driftCorrections += 1),
  }, rate);
}

/** Ask the server for the head of the queue and start loading what is not loaded yet. */
function refill() {
  if (refilling) {
    refillAgain = true;
    return refilling;
  }
  refilling = (async () => {
    try {
      do {
        refillAgain = false;
        const { data } = await api.queue(experimentId, QUEUE_N);
        showProgress(data.progress);
        if (studyDone(data.progress)) return;
        const pending = outbox.pendingIds();
        for (const a of data.assignments || []) {
          // Answered here but not yet acknowledged: the server still lists it as open.
          if (pending.assignments.has(a.assignment_id) || pending.comparisons.has(a.comparison_id)) continue;
          if (answered.has(a.comparison_id)) continue;
          // Already on screen or loading (an undone pair may come back under a new id).
          if (onPage(a.comparison_id)) continue;
          ahead.push(makePlayer(a));
        }
        lastRefillFailed = false;
        closedDetail = null;
        setOffline(false);
      } while (refillAgain);
    } catch (err) {
      handleFetchError(err);
    } finally {
      refilling = null;
    }
    if (!current) showNext(null);
  })();
  return refilling;
}

/** A participant whose quota is met (or whose study closed), with every answer saved,
 * goes back to the study link: it shows the completion code or redirects. */
function studyDone(progress) {
  if (!studyUrl || !progress || progress.quota_remaining !== 0 || outbox.pendingCount > 0) return false;
  stats.state = "study-done";
  window.location.assign(studyUrl);
  return true;
}

function handleFetchError(err) {
  if (err instanceof ApiError && err.status === 401) {
    signedOut = true;
    showStageMessage("You are signed out. ", { href: `/login?next=/label/${experimentId}`, text: "Sign in again" });
    stats.state = "error";
    return;
  }
  if (err instanceof ApiError && err.status === 404) {
    // Paused, finished or gone: the pair on screen can still be answered (the answer is
    // kept here while the experiment is paused); ask again now and then.
    closedDetail = err.detail;
    if (!current) showClosed();
    return;
  }
  lastRefillFailed = true;
  setOffline(true, err.message);
  schedulePoll();
}

function setOffline(offline, why) {
  if (offline) {
    stats.state = current ? stats.state : "offline";
    notice(`Cannot reach the server (${why}). Answers are kept in this browser and sent when it is back.`, "warn");
  } else if (el.notice.dataset.kind === "warn" && el.notice.textContent.startsWith("Cannot reach")) {
    notice("");
  }
}

function schedulePoll(ms = EMPTY_POLL_MS) {
  clearTimeout(pollTimer);
  pollTimer = setTimeout(() => {
    pollTimer = 0;
    if (!current && !signedOut) refill();
  }, ms);
}

function showClosed() {
  showStageMessage(`This experiment is not taking labels now: ${closedDetail} Checking again every ${CLOSED_POLL_MS / 1000} s.`);
  stats.state = "closed";
  pendingSwitch = null;
  schedulePoll(CLOSED_POLL_MS);
}

/** Put the next loaded pair on screen; t0 is the keypress that asked for it. */
function showNext(t0, kind = "answer") {
  if (current) {
    // Keep the pair just answered loaded (hidden): undo then shows it without a reload.
    if (previous) previous.dispose();
    previous = current;
    previous.stop();
    current = null;
  }
  const next = ahead.shift();
  if (!next) {
    stats.current = null;
    updateButtons();
    if (refilling) {
      // The look-ahead ran dry (answers faster than the server hands out pairs):
      // the wait until the next pair plays still counts as switch latency.
      showStageMessage("Loading the next pair…");
      stats.state = "loading";
      pendingSwitch = t0 === null ? pendingSwitch : { t0, kind };
    } else if (signedOut || stats.state === "error") {
      pendingSwitch = null;
    } else if (closedDetail !== null) {
      showClosed();
    } else if (lastRefillFailed) {
      showStageMessage("Cannot reach the server — trying again every few seconds.");
      stats.state = "offline";
      pendingSwitch = null;
    } else {
      showStageMessage("No pairs waiting — checking again every few seconds.");
      stats.state = "empty";
      pendingSwitch = null;
      schedulePoll();
    }
    return;
  }
  hideStageMessage();
  current = next;
  pendingSwitch = t0 === null ? pendingSwitch : { t0, kind };
  current.start();
  stats.state = "playing";
  stats.current = current.snapshot();
  updateButtons();
  if (ahead.length < QUEUE_N - 1) refill();
}

function onBothPlaying(player) {
  if (player !== current) return;
  const now = player.bothPlayingAt;
  if (stats.initialMs === null) stats.initialMs = Math.round(now);
  if (pendingSwitch) {
    const ms = Math.round((now - pendingSwitch.t0) * 10) / 10;
    const { t0, kind } = pendingSwitch;
    pendingSwitch = null;
    if (kind === "undo") {
      stats.undoMs.push(ms);
      return;
    }
    stats.switchMs.push(ms);
    stats.lastSwitchMs = ms;
    // The first presented frames arrive a moment later; record them when they do.
    const waitFrames = () => {
      if (player.bothFramesAt !== null) stats.firstFrameMs.push(Math.round((player.bothFramesAt - t0) * 10) / 10);
      else if (player === current && performance.now() - t0 < 3000) requestAnimationFrame(waitFrames);
    };
    waitFrames();
  }
  stats.current = player.snapshot();
}

const reportedErrors = new WeakSet();

function onClipError(player) {
  if (player !== current) return;
  if (!reportedErrors.has(player)) {
    reportedErrors.add(player);
    stats.errors.push({ assignmentId: player.assignment.assignment_id, errors: { ...player.errors } });
  }
  const sides = Object.keys(player.errors).map((side) => `the ${side} clip`);
  showStageMessage(`Could not load ${sides.join(" and ")}. Press ${SKIP.hint} or “${SKIP.label}” to move on (skips are kept and the operator sees them).`, null, true);
  stats.state = "clip-error";
}

function onClipSlow(player) {
  if (player !== current) return;
  showStageMessage(`The clips are slow to load… You can wait, or press ${SKIP.hint} to skip this pair.`, null, true);
}

// ---------------------------------------------------------------- answers

/** What the page says an answer was: "Left is better", "Left is slightly better". */
function answerText(choice, strength) {
  if (!strength) return CHOICE_TEXT[choice];
  return `${choice === "left" ? "Left" : "Right"} is ${STRENGTH_TEXT[strength]}`;
}

function answer(choice, strength, t0) {
  if (!current || signedOut) return;
  const player = current;
  const a = player.assignment;
  // The time the labeller watched both clips; null if they answered before both played.
  const responseMs = player.bothPlayingAt === null ? null : Math.max(0, Math.round(t0 - player.bothPlayingAt));
  const ref = outbox.post({
    assignmentId: a.assignment_id,
    comparisonId: a.comparison_id,
    choice,
    strength,
    responseMs,
    restoreOf: a.restoreOf || null,
  });
  history.push({ ref, assignment: a, choice, strength });
  answered.add(a.comparison_id);
  if (history.length > KEEP_HISTORY) history.shift();
  stats.answers += 1;
  notice(`${answerText(choice, strength)} — saving…`);
  flash(choice, strength);
  showNext(t0);
}

function undo() {
  const last = history.pop();
  if (!last) {
    notice("Nothing to undo.");
    return;
  }
  const how = outbox.undo(last.ref);
  answered.delete(last.assignment.comparison_id);
  stats.undos += 1;
  // The pair on screen goes back to the front of the queue, still loaded.
  if (current) {
    current.stop();
    ahead.unshift(current);
    current = null;
  }
  // Same clips, same sides. If the answer reached the server, the server hands the pair
  // back on DELETE (possibly under a new assignment id): the next answer goes there.
  const restored = { ...last.assignment, restoreOf: how === "queued" ? last.ref : last.assignment.restoreOf || null };
  let player;
  if (previous && previous.assignment.comparison_id === restored.comparison_id) {
    player = previous;
    player.assignment = restored;
    previous = null;
  } else {
    player = makePlayer(restored);
  }
  ahead.unshift(player);
  showNext(performance.now(), "undo");
  notice(`Undone: ${answerText(last.choice, last.strength)}. Answer this pair again.`);
}

function onOutboxChange(state) {
  stats.outbox = state;
  const s = el.saveState;
  if (state.blocked) {
    s.dataset.state = "failed";
    s.textContent = `Not saved: ${state.blocked} ${state.pending} answer(s) kept in this browser.`;
    if (state.blocked.startsWith("You are signed out")) {
      signedOut = true;
      showStageMessage("You are signed out. Your answers are kept in this browser. ", { href: `/login?next=/label/${experimentId}`, text: "Sign in again" });
    }
  } else if (state.retryAt !== null) {
    const secs = Math.max(1, Math.round((state.retryAt - Date.now()) / 1000));
    s.dataset.state = "failed";
    s.textContent = `Not sent yet (${state.lastError}) — retrying in ${secs} s; ${state.pending} waiting`;
  } else if (state.pending > 0) {
    s.dataset.state = "saving";
    s.textContent = state.pending === 1 ? "Saving…" : `Saving ${state.pending} answers…`;
  } else if (state.sent > 0 || state.failed > 0) {
    s.dataset.state = state.failed > 0 ? "failed" : "saved";
    s.textContent = state.failed > 0 ? `Saved; ${state.failed} answer(s) refused` : "All answers saved";
  }
  if (state.refused) {
    const op = state.done;
    notice(`An answer was not saved: ${state.refused.message}.`, "warn");
    stats.errors.push({ refused: state.refused.status, op });
  } else if (state.done && state.done.kind === "post") {
    notice(`${answerText(state.done.choice, state.done.strength)} — saved.`);
  }
  if (state.done) refill(); // the server's queue has moved on; top up the look-ahead
  updateButtons();
}

// ---------------------------------------------------------------- page furniture

function showProgress(p) {
  if (!p) return;
  el.today.textContent = String(p.labelled_today);
  el.remaining.textContent = String(studyUrl && p.quota_remaining !== null ? p.quota_remaining : p.queue_remaining);
  // A reload after answering: nothing sent from this tab yet, but the server holds answers.
  if (el.saveState.dataset.state === "idle" && p.labelled_total > 0) {
    el.saveState.dataset.state = "saved";
    el.saveState.textContent = "All answers saved";
  }
}

function showStageMessage(text, link = null, overlay = false) {
  const m = el.stageMessage;
  m.textContent = text;
  if (link) {
    const a = document.createElement("a");
    a.href = link.href;
    a.textContent = link.text;
    m.append(a);
  }
  m.classList.toggle("overlay", overlay);
  m.hidden = false;
}

function hideStageMessage() {
  el.stageMessage.hidden = true;
  el.stageMessage.textContent = "";
}

function notice(text, kind = "info") {
  el.notice.textContent = text;
  el.notice.dataset.kind = kind;
}

function flash(choice, strength) {
  const b = el.answers.find((x) => x.dataset.choice === choice && (x.dataset.strength || null) === (strength || null));
  if (!b) return;
  b.classList.remove("flash");
  void b.offsetWidth; // restart the animation
  b.classList.add("flash");
}

function updateButtons() {
  const has = current !== null && !signedOut;
  for (const b of el.answers) b.disabled = !has;
  el.toggle.disabled = !has;
  el.replay.disabled = !has;
  el.slower.disabled = rate <= RATES.speeds[0];
  el.faster.disabled = rate >= RATES.speeds[RATES.speeds.length - 1];
  el.undo.disabled = history.length === 0 || signedOut;
  el.toggle.querySelector(".btn-label").textContent = current && current.paused ? "Play" : "Pause";
}

function togglePlay() {
  if (!current) return;
  current.toggle();
  updateButtons();
}

function replay() {
  if (!current) return;
  current.replay();
  updateButtons();
}

// ---------------------------------------------------------------- playback speed

function savedRate() {
  let saved = NaN;
  try {
    saved = Number(localStorage.getItem(RATE_KEY));
  } catch {
    // Storage disabled: every visit starts at the normal speed.
  }
  return RATES.speeds.includes(saved) ? saved : RATES.normal;
}

/** Both clips of every pair (on screen, loading ahead, kept for undo) at ``next``. */
function setRate(next) {
  rate = next;
  try {
    if (rate === RATES.normal) localStorage.removeItem(RATE_KEY);
    else localStorage.setItem(RATE_KEY, String(rate));
  } catch {
    // Storage full or disabled: the rate still holds in this tab.
  }
  for (const p of [current, previous, ...ahead]) if (p) p.setRate(rate);
  showRate();
  updateButtons();
}

function showRate() {
  stats.rate = rate;
  el.speed.textContent = `${rate}×`;
  if (rate === RATES.normal) delete el.speed.dataset.changed;
  else el.speed.dataset.changed = "";
}

function stepRate(step) {
  const speeds = RATES.speeds;
  const i = speeds.indexOf(rate);
  const next = speeds[Math.min(speeds.length - 1, Math.max(0, (i < 0 ? speeds.indexOf(RATES.normal) : i) + step))];
  if (next !== rate) setRate(next);
  notice(`Speed ${next}×`);
}

function toggleHelp() {
  if (el.help.open) el.help.close();
  else el.help.showModal();
}

// ---------------------------------------------------------------- input

// What the page actions of the key map do; repeat: whether a held key does it again.
// Every other action in the map is an answer with that choice (never repeated: a held
// key must not answer several pairs).
const PAGE_ACTIONS = {
  toggle: { run: togglePlay, repeat: false },
  replay: { run: replay, repeat: true },
  slower: { run: () => stepRate(-1), repeat: false },
  faster: { run: () => stepRate(+1), repeat: false },
  undo: { run: undo, repeat: false },
  help: { run: toggleHelp, repeat: true },
};

/** The name a keydown is looked up by: "E" -> "e", "Space" -> " ", "Control+Z" -> "Control+z",
 * "Shift+ArrowLeft" as written. */
function keyName(key, modifier = "") {
  const k = key === "Space" ? " " : key.length === 1 ? key.toLowerCase() : key;
  return modifier ? `${modifier}+${k}` : k;
}

/** Key name -> {action, strength}, from the key map. */
function keyLookup(map) {
  const lookup = new Map();
  for (const { action, strength, keys } of map) {
    for (const key of keys) {
      const [, modifier, name] = /^(?:(Control|Shift)\+)?(.+)$/.exec(key);
      lookup.set(keyName(name, modifier), { action, strength: strength || null });
    }
  }
  return lookup;
}

function onKeyDown(e) {
  if (e.defaultPrevented || e.isComposing) return;
  const t = e.target;
  if (t && (t.isContentEditable || ["INPUT", "TEXTAREA", "SELECT"].includes(t.tagName))) return;
  const plain = KEY_ACTIONS.get(keyName(e.key));
  if (el.help.open) {
    if (plain && plain.action === "help") {
      e.preventDefault();
      el.help.close();
    }
    return; // Esc and Tab belong to the dialog
  }
  const t0 = e.timeStamp > 0 ? e.timeStamp : performance.now();
  let entry;
  if (e.ctrlKey || e.metaKey) entry = KEY_ACTIONS.get(keyName(e.key, "Control")); // Cmd counts as Ctrl
  else if (!e.altKey) {
    // Shift with a named key (an arrow) may mean more ("slightly"); a character such as
    // "?" already says whether Shift was held. Where the map has no Shift entry, Shift
    // changes nothing.
    if (e.shiftKey && e.key.length > 1) entry = KEY_ACTIONS.get(keyName(e.key, "Shift"));
    entry = entry || plain;
  }
  if (!entry) return; // not ours: browser shortcuts (Ctrl, Cmd or Alt with other keys) stay the browser's
  // No page scroll (arrows, Space), and no "click" of a focused button (Space).
  e.preventDefault();
  const page = PAGE_ACTIONS[entry.action];
  if (e.repeat && !(page && page.repeat)) return;
  if (page) page.run();
  else answer(entry.action, entry.strength, t0);
}

// Space on a focused button would click it on keyup; Space means pause/play here.
function onKeyUp(e) {
  if (e.key === " " && !el.help.open) e.preventDefault();
}

document.addEventListener("keydown", onKeyDown);
document.addEventListener("keyup", onKeyUp);
for (const b of el.answers) {
  const t = (e) => (e.timeStamp > 0 ? e.timeStamp : performance.now());
  b.addEventListener("click", (e) => answer(b.dataset.choice, b.dataset.strength || null, t(e)));
}
el.toggle.addEventListener("click", togglePlay);
el.replay.addEventListener("click", replay);
el.slower.addEventListener("click", () => stepRate(-1));
el.faster.addEventListener("click", () => stepRate(+1));
el.undo.addEventListener("click", undo);
el.helpButton.addEventListener("click", toggleHelp);
window.addEventListener("beforeunload", (e) => {
  // Unsent answers survive in localStorage, but say so rather than let the tab close silently.
  if (outbox.pendingCount > 0) {
    e.preventDefault();
    e.returnValue = "";
  }
});
// Keep the snapshot the test reads fresh (cheap: a few numbers, four times a second).
setInterval(() => {
  if (current) stats.current = current.snapshot();
}, 250);
// Keep the retry countdown honest.
setInterval(() => {
  if (outbox.retryAt !== null) onOutboxChange(outbox.state());
}, 1000);

window.preflabSnapshot = () => (current ? current.snapshot() : null);

showRate();
updateButtons();
onOutboxChange(outbox.state());
outbox.flushNow(); // answers left unsent by an earlier visit go first
refill();
