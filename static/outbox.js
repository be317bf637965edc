// Answers on their way to the server, in order, kept in localStorage until the server
// has them: a dropped connection or a closed tab never loses a label.
//
// The log holds two kinds of operation, sent one at a time in the order made:
//   {kind: "post", ref, assignmentId, comparisonId, choice, strength, responseMs, answeredAt, restoreOf?}
//   {kind: "undo", ref}            (delete the label the post with this ref created)
// Sending twice is safe: the server answers an identical repeated POST with the label
// it already holds. An answer given after an undo belongs to the assignment the
// server handed back on DELETE, so it waits (in order) for that undo to land.

import { ApiError } from "./api.js";

const BACKOFF_MS = [1000, 2000, 4000, 8000, 15000];
const KEEP_RESULTS = 50;

/** The server's code for an experiment that takes no answers now (paused or done), if that is why. */
function closedCode(err) {
  const code = err.body && typeof err.body === "object" ? err.body.code : null;
  return code === "experiment_paused" || code === "experiment_done" ? code : null;
}

export class Outbox {
  /**
   * @param {import("./api.js").Api} api
   * @param {number} experimentId
   * @param {string} storageKey localStorage key (per labeller and experiment)
   * @param {(state: object) => void} onChange called after every change of state
   */
  constructor(api, experimentId, storageKey, onChange) {
    this.api = api;
    this.experimentId = experimentId;
    this.storageKey = storageKey;
    this.onChange = onChange || (() => {});
    this.ops = [];
    this.results = {};     // ref -> {labelId, reassignedId}
    this.inFlight = null;  // the op being sent now
    this.retryAt = null;   // when the next try is due, after a failure
    this.attempt = 0;
    this.lastError = null; // what went wrong last (kept until a send succeeds)
    this.blocked = null;   // a reason sending stopped until the user acts (signed out)
    this.sent = 0;
    this.failed = [];      // answers the server refused for good: [{op, status, detail}]
    this._timer = 0;
    this._seq = 0;
    this._load();
    window.addEventListener("online", () => this.flushNow());
  }

  _load() {
    try {
      const saved = JSON.parse(localStorage.getItem(this.storageKey) || "null");
      if (saved && Array.isArray(saved.ops)) {
        this.ops = saved.ops;
        this.results = saved.results || {};
      }
    } catch {
      // A corrupt entry must not stop the page; nothing in it can be trusted.
      this.ops = [];
    }
  }

  _save() {
    const refs = Object.keys(this.results);
    if (refs.length > KEEP_RESULTS) {
      const live = new Set(this.ops.map((o) => o.ref).concat(this.ops.map((o) => o.restoreOf)));
      for (const ref of refs.slice(0, refs.length - KEEP_RESULTS)) if (!live.has(ref)) delete this.results[ref];
    }
    try {
      localStorage.setItem(this.storageKey, JSON.stringify({ ops: this.ops, results: this.results }));
    } catch {
      // Storage full or disabled: the answers still live in memory for this tab.
    }
  }

  newRef() {
    this._seq += 1;
    return `${Date.now().toString(36)}-${this._seq}-${Math.random().toString(36).slice(2, 8)}`;
  }

  /** Assignment and comparison ids answered here but not yet acknowledged by the server. */
  pendingIds() {
    const assignments = new Set();
    const comparisons = new Set();
    for (const op of this.ops) {
      if (op.kind !== "post") continue;
      assignments.add(op.assignmentId);
      comparisons.add(op.comparisonId);
    }
    return { assignments, comparisons };
  }

  /** Comparisons the log answers (a later undo in the log takes its answer back). */
  answeredComparisons() {
    const byRef = new Map();
    for (const op of this.ops) {
      if (op.kind === "post") byRef.set(op.ref, op.comparisonId);
      else byRef.delete(op.ref);
    }
    return new Set(byRef.values());
  }

  get pendingCount() {
    return this.ops.length;
  }

  state() {
    return {
      pending: this.ops.length,
      sending: this.inFlight !== null,
      retryAt: this.retryAt,
      lastError: this.lastError,
      blocked: this.blocked,
      sent: this.sent,
      failed: this.failed.length,
    };
  }

  post({ assignmentId, comparisonId, choice, strength = null, responseMs, restoreOf = null }) {
    const ref = this.newRef();
    // answeredAt: this browser's clock when the answer was given; the server keeps it
    // beside the time it stored the label (they differ when the answer waited here).
    const answeredAt = new Date().toISOString();
    this.ops.push({ kind: "post", ref, assignmentId, comparisonId, choice, strength, responseMs, answeredAt, restoreOf, tries: 0 });
    this._changed();
    return ref;
  }

  /**
   * Take back the answer made under ``ref``. Returns "cancelled" when it had not left
   * this browser yet (nothing to tell the server), else "queued".
   */
  undo(ref) {
    const i = this.ops.findIndex((o) => o.kind === "post" && o.ref === ref);
    if (i >= 0 && this.ops[i].tries === 0 && this.inFlight !== this.ops[i]) {
      this.ops.splice(i, 1);
      this._changed();
      return "cancelled";
    }
    this.ops.push({ kind: "undo", ref, tries: 0 });
    this._changed();
    return "queued";
  }

  /** The assignment id the server gave back when the answer ``ref`` was undone, if known. */
  reassignedId(ref) {
    return this.results[ref] ? this.results[ref].reassignedId : undefined;
  }

  flushNow() {
    if (this.blocked) return;
    clearTimeout(this._timer);
    this.retryAt = null;
    this._pump();
  }

  _changed() {
    this._save();
    this.onChange(this.state());
    this._pump();
  }

  async _pump() {
    if (this.inFlight || this.blocked || this.retryAt !== null) return;
    while (this.ops.length && !this.blocked) {
      const op = this.ops[0];
      this.inFlight = op;
      op.tries += 1;
      this._save();
      this.onChange(this.state());
      let outcome;
      try {
        outcome = await this._send(op);
      } catch (err) {
        outcome = this._classify(err);
      }
      this.inFlight = null;
      if (outcome.retry) {
        this.lastError = outcome.message;
        const delay = BACKOFF_MS[Math.min(this.attempt, BACKOFF_MS.length - 1)];
        this.attempt += 1;
        this.retryAt = Date.now() + delay;
        this._timer = setTimeout(() => {
          this.retryAt = null;
          this._pump();
        }, delay);
        this._save();
        this.onChange(this.state());
        return;
      }
      if (outcome.blocked) {
        this.blocked = outcome.message;
        this.onChange(this.state());
        return;
      }
      // Done with this op: acknowledged, or refused for good (reported, not retried).
      this.ops.shift();
      this.attempt = 0;
      this.lastError = null;
      if (outcome.refused) this.failed.push({ op, status: outcome.status, detail: outcome.message });
      else this.sent += 1;
      this._save();
      this.onChange({ ...this.state(), done: op, refused: outcome.refused ? outcome : null });
    }
  }

  _classify(err) {
    if (err instanceof ApiError) {
      if (err.status === 401) return { blocked: true, message: "You are signed out." };
      if (err.status === 403) {
        // Usually a newer sign-in (another tab) replaced this page's CSRF token.
        return { blocked: true, message: "This page's session changed (signed in again elsewhere?): reload the page." };
      }
      if (closedCode(err) === "experiment_paused") {
        // Nothing was stored; the answer stays here and goes once the experiment resumes.
        return { retry: true, message: "the experiment is paused; answers wait in this browser until it resumes" };
      }
      if (err.retryable) return { retry: true, message: err.message };
      return { refused: true, status: err.status, message: err.detail };
    }
    return { retry: true, message: err.message || String(err) };
  }

  async _send(op) {
    if (op.kind === "undo") return this._sendUndo(op);
    let assignmentId = op.assignmentId;
    if (op.restoreOf && this.results[op.restoreOf] && this.results[op.restoreOf].reassignedId) {
      assignmentId = this.results[op.restoreOf].reassignedId;
    }
    try {
      const { data } = await this.api.postLabel(assignmentId, op.choice, op.responseMs, op.answeredAt, op.strength);
      this.results[op.ref] = { labelId: data.id };
      return { ok: true, label: data };
    } catch (err) {
      if (err instanceof ApiError && err.status === 409 && !closedCode(err)) return this._changeExisting(op);
      throw err;
    }
  }

  // 409: this pair already holds a different answer of ours (e.g. a POST whose reply was
  // lost, then undone here before we knew its label id). Change that label instead.
  async _changeExisting(op) {
    const { data } = await this.api.myLabels(this.experimentId, 200);
    const rows = Array.isArray(data) ? data : data.data || [];
    const mine = rows.find((l) => l.comparison_id === op.comparisonId);
    if (!mine) return { refused: true, status: 409, message: "the server holds a different answer for this pair" };
    const { data: label } = await this.api.putLabel(mine.id, op.choice, op.responseMs, op.strength);
    this.results[op.ref] = { labelId: label.id };
    return { ok: true, label };
  }

  async _sendUndo(op) {
    const result = this.results[op.ref];
    if (!result || !result.labelId) {
      // The answer never became a label (the server refused it): nothing to take back.
      return { ok: true };
    }
    try {
      const { data } = await this.api.deleteLabel(result.labelId);
      if (data && data.assignment) result.reassignedId = data.assignment.assignment_id;
      result.labelId = null;
      return { ok: true, assignment: data && data.assignment };
    } catch (err) {
      if (err instanceof ApiError && err.status === 404) {
        result.labelId = null; // already gone
        return { ok: true };
      }
      throw err;
    }
  }
}
