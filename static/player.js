// Two clips that play as one: started together, looped together, kept within 50 ms,
// always at one playback rate (setRate sets both).
//
// Each pair of <video> elements is created as soon as its assignment is known (up to
// two pairs ahead of the one on screen) with preload="auto", hidden. Showing the next
// pair is then only "unhide and play": no network request sits between an answer and
// the next clips playing.

const DRIFT_LIMIT_S = 0.05;   // seek the right clip when the two differ by more (clip time)
const DRIFT_COOLDOWN_MS = 300; // let a correcting seek land before judging again
const SLOW_LOAD_MS = 8000;    // say so when clips have not started after this long

const SIDES = ["left", "right"];

function describeMediaError(video) {
  const err = video.error;
  if (!err) return "unknown error";
  const names = { 1: "loading was aborted", 2: "network error", 3: "the video could not be decoded", 4: "the file is missing or not a playable video" };
  return names[err.code] || `media error ${err.code}`;
}

export class PairPlayer {
  /**
   * @param {object} assignment the server's Assignment (left/right clip with url)
   * @param {HTMLElement} stage where the pair's element goes
   * @param {{onBothPlaying?: Function, onError?: Function, onSlow?: Function, onDrift?: Function}} hooks
   * @param {number} rate the playback rate of both clips (1: normal speed)
   */
  constructor(assignment, stage, hooks = {}, rate = 1) {
    this.assignment = assignment;
    this.hooks = hooks;
    this.rate = rate;
    this.errors = {};            // side -> message
    this.active = false;
    this.userPaused = false;
    this.startedAt = null;       // performance.now() when start() was called
    this.bothPlayingAt = null;   // first moment both fired "playing" after start()
    this.bothFramesAt = null;    // first moment both presented a frame (requestVideoFrameCallback)
    this.driftCorrections = 0;
    this._playingSeen = new Set();
    this._framesSeen = new Set();
    this._lastCorrection = 0;
    this._seekLag = 0;           // clip seconds a correcting seek aims ahead of the left clip (learned)
    this._corrected = false;     // the last look at the drift corrected it
    this._raf = 0;
    this._slowTimer = 0;

    this.el = document.createElement("div");
    this.el.className = "pair";
    this.el.hidden = true;
    this.el.dataset.assignmentId = String(assignment.assignment_id);
    this.el.dataset.comparisonId = String(assignment.comparison_id);
    this.videos = {};
    for (const side of SIDES) {
      const clip = assignment[side];
      const figure = document.createElement("figure");
      figure.className = `clip clip-${side}`;
      figure.dataset.side = side;
      figure.dataset.clipId = String(clip.clip_id);
      const caption = document.createElement("figcaption");
      caption.textContent = side === "left" ? "Left" : "Right";
      const video = document.createElement("video");
      video.muted = true;            // muted clips may autoplay in every browser
      video.defaultMuted = true;
      video.playsInline = true;
      video.preload = "auto";
      video.disablePictureInPicture = true;
      video.setAttribute("aria-label", `${caption.textContent} clip`);
      video.dataset.side = side;
      video.dataset.clipId = String(clip.clip_id);
      const error = document.createElement("div");
      error.className = "clip-error";
      error.hidden = true;
      error.setAttribute("role", "alert");
      // Both rates before the source: loading resets playbackRate to defaultPlaybackRate.
      video.defaultPlaybackRate = rate;
      video.playbackRate = rate;
      video.addEventListener("playing", () => this._onPlaying(side));
      video.addEventListener("ended", () => this._onEnded());
      video.addEventListener("error", () => this._onError(side, video));
      figure.append(caption, video, error);
      this.el.append(figure);
      this.videos[side] = video;
      video.src = clip.url; // set last: starts the (pre)load
    }
    stage.append(this.el);
  }

  get failed() {
    return Object.keys(this.errors).length > 0;
  }

  get paused() {
    return this.userPaused;
  }

  /** Show the pair and play both clips from the start. */
  start() {
    this.active = true;
    this.userPaused = false;
    this.el.hidden = false;
    this.startedAt = performance.now();
    this.bothPlayingAt = null;
    this.bothFramesAt = null;
    this._playingSeen.clear();
    this._framesSeen.clear();
    this._restart();
    this._watchFrames();
    this._loop();
    clearTimeout(this._slowTimer);
    this._slowTimer = setTimeout(() => {
      if (this.active && this.bothPlayingAt === null && !this.failed && this.hooks.onSlow) this.hooks.onSlow(this);
    }, SLOW_LOAD_MS);
    if (this.failed && this.hooks.onError) this.hooks.onError(this);
  }

  /** Hide the pair and stop playing, keeping what was loaded (it may be shown again). */
  stop() {
    this.active = false;
    cancelAnimationFrame(this._raf);
    clearTimeout(this._slowTimer);
    for (const v of Object.values(this.videos)) {
      v.pause();
    }
    this.el.hidden = true;
  }

  /** Let go of the videos' buffers and decoders. */
  dispose() {
    this.stop();
    for (const v of Object.values(this.videos)) {
      v.removeAttribute("src");
      v.load();
    }
    this.el.remove();
  }

  pause() {
    this.userPaused = true;
    for (const v of Object.values(this.videos)) v.pause();
  }

  play() {
    this.userPaused = false;
    this._playBoth();
  }

  toggle() {
    if (this.userPaused) this.play();
    else this.pause();
    return this.userPaused;
  }

  replay() {
    this.userPaused = false;
    this._restart();
  }

  /** Play both clips at ``rate`` (1: normal speed), from where they are. */
  setRate(rate) {
    this.rate = rate;
    for (const v of Object.values(this.videos)) {
      v.defaultPlaybackRate = rate;
      v.playbackRate = rate;
    }
    // The two rates change a moment apart: judge the drift afresh at the new rate.
    this._seekLag = 0;
    this._lastCorrection = performance.now();
  }

  _restart() {
    for (const v of Object.values(this.videos)) {
      if (v.currentTime !== 0) v.currentTime = 0;
    }
    this._playBoth();
  }

  _playBoth() {
    if (!this.active || this.userPaused) return;
    for (const side of SIDES) {
      const v = this.videos[side];
      if (this.errors[side]) continue;
      const p = v.play();
      // A rejected play() (a load error, or the pair being hidden meanwhile) is reported
      // by the "error" event or is harmless; it must not surface as an unhandled rejection.
      if (p && p.catch) p.catch(() => {});
    }
  }

  _onPlaying(side) {
    if (!this.active) return;
    this._playingSeen.add(side);
    if (this.bothPlayingAt === null && this._playingSeen.size === SIDES.length) {
      this.bothPlayingAt = performance.now();
      clearTimeout(this._slowTimer);
      if (this.hooks.onBothPlaying) this.hooks.onBothPlaying(this);
    }
  }

  _watchFrames() {
    for (const side of SIDES) {
      const v = this.videos[side];
      if (typeof v.requestVideoFrameCallback !== "function") return;
      v.requestVideoFrameCallback(() => {
        if (!this.active) return;
        this._framesSeen.add(side);
        if (this.bothFramesAt === null && this._framesSeen.size === SIDES.length) this.bothFramesAt = performance.now();
      });
    }
  }

  // One clock for both: neither video loops on its own. When a clip ends it holds its
  // last frame until the other has ended too, then both restart together, so a pair
  // of unequal lengths still starts every loop in step.
  _onEnded() {
    if (!this.active || this.userPaused) return;
    const live = SIDES.filter((s) => !this.errors[s]).map((s) => this.videos[s]);
    if (live.every((v) => v.ended)) this._restart();
  }

  _loop() {
    cancelAnimationFrame(this._raf);
    const tick = () => {
      if (!this.active) return;
      this._correctDrift();
      this._raf = requestAnimationFrame(tick);
    };
    this._raf = requestAnimationFrame(tick);
  }

  // A seek takes a while to land, and the left clip plays on meanwhile (twice as far at
  // 2×): a seek to the left clip's time would land behind it, by more the faster they
  // play, and at 2× past the limit, so that every correction called for the next. So a
  // correcting seek aims ahead by how far the last one landed behind (at this rate).
  _correctDrift() {
    if (this.userPaused || this.failed) return;
    const a = this.videos.left;
    const b = this.videos.right;
    if (a.paused || b.paused || a.seeking || b.seeking || a.ended || b.ended) return;
    if (a.readyState < 3 || b.readyState < 3) return;
    const now = performance.now();
    if (now - this._lastCorrection < DRIFT_COOLDOWN_MS) return;
    const shorter = Math.min(a.duration || 0, b.duration || 0);
    const t = a.currentTime;
    // Past the shorter clip's end the two are meant to differ (it holds its last frame).
    if (!(shorter > 0) || t >= shorter - 0.1 || b.currentTime >= shorter - 0.1) return;
    const drift = t - b.currentTime; // > 0: the right clip is behind
    if (Math.abs(drift) > DRIFT_LIMIT_S) {
      // Behind again right after a correction: that seek landed short by about this much.
      const lag = this._corrected && now - this._lastCorrection < 2 * DRIFT_COOLDOWN_MS + 200 ? drift : 0;
      this._seekLag = Math.min(0.5, Math.max(0, this._seekLag + lag));
      b.currentTime = Math.min(t + this._seekLag, shorter - 0.1);
      this._lastCorrection = now;
      this._corrected = true;
      this.driftCorrections += 1;
      if (this.hooks.onDrift) this.hooks.onDrift(this);
    } else {
      this._corrected = false;
    }
  }

  _onError(side, video) {
    if (this.errors[side]) return;
    this.errors[side] = describeMediaError(video);
    const url = this.assignment[side].url;
    // The media error says little; a HEAD request tells "missing" from "signed out".
    fetch(url, { method: "HEAD", credentials: "same-origin", cache: "no-store" })
      .then((r) => {
        if (r.status === 404) this.errors[side] = "the file is missing on the server (HTTP 404)";
        else if (r.status === 401) this.errors[side] = "you are signed out (HTTP 401)";
        else if (!r.ok) this.errors[side] = `the server answered HTTP ${r.status}`;
      })
      .catch(() => {})
      .finally(() => {
        this._showErrors();
        if (this.active && this.hooks.onError) this.hooks.onError(this);
      });
    this._showErrors();
    if (this.active && this.hooks.onError) this.hooks.onError(this);
  }

  _showErrors() {
    for (const side of SIDES) {
      const box = this.el.querySelector(`.clip-${side} .clip-error`);
      if (this.errors[side]) {
        box.textContent = `This clip could not be loaded: ${this.errors[side]}.`;
        box.hidden = false;
      }
    }
  }

  /** What the page and the browser test read: which clip is where, and how it plays. */
  snapshot() {
    const v = (side) => {
      const x = this.videos[side];
      return {
        clipId: this.assignment[side].clip_id,
        currentTime: x.currentTime,
        paused: x.paused,
        readyState: x.readyState,
        playbackRate: x.playbackRate,
      };
    };
    // bothPlaying: the page has seen both clips fire "playing" since start() (what its
    // switch latency waits for); the media state alone can run ahead of that event.
    return {
      assignmentId: this.assignment.assignment_id,
      comparisonId: this.assignment.comparison_id,
      bothPlaying: this.bothPlayingAt !== null,
      rate: this.rate,
      driftCorrections: this.driftCorrections,
      left: v("left"),
      right: v("right"),
    };
  }
}
