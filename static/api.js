// The page's client for preflab's REST API (/api/v1). The session cookie signs the
// calls; unsafe methods also send the CSRF token the server put in <meta name="csrf-token">.

const UNSAFE = new Set(["POST", "PUT", "PATCH", "DELETE"]);

/** A reply the server gave with a non-2xx status (the network itself worked). */
export class ApiError extends Error {
  constructor(status, detail, body) {
    super(`HTTP ${status}: ${detail}`);
    this.name = "ApiError";
    this.status = status;
    this.detail = detail;
    this.body = body;
  }

  /** Worth sending again later: the server was down, overloaded or timed out. */
  get retryable() {
    return this.status >= 500 || this.status === 408 || this.status === 429;
  }
}

/** The request never got an HTTP answer (offline, DNS, connection reset, timeout). */
export class NetworkError extends Error {
  constructor(cause) {
    super(`network error: ${cause && cause.message ? cause.message : cause}`);
    this.name = "NetworkError";
    this.retryable = true;
  }
}

function detailOf(body, fallback) {
  if (body && typeof body === "object" && "detail" in body) {
    const d = body.detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) return d.map((e) => e.msg || JSON.stringify(e)).join("; ");
    return JSON.stringify(d);
  }
  return fallback;
}

export class Api {
  constructor(base, csrfToken, { timeoutMs = 10000 } = {}) {
    this.base = base.replace(/\/$/, "");
    this.csrfToken = csrfToken;
    this.timeoutMs = timeoutMs;
  }

  async request(method, path, body) {
    const headers = { Accept: "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (UNSAFE.has(method)) headers["X-CSRF-Token"] = this.csrfToken;
    const controller = new AbortController();
    const timer = setTimeout(() => controller.abort(new Error("timed out")), this.timeoutMs);
    let response;
    try {
      response = await fetch(this.base + path, {
        method,
        headers,
        body: body === undefined ? undefined : JSON.stringify(body),
        credentials: "same-origin",
        cache: "no-store",
        signal: controller.signal,
      });
    } catch (err) {
      throw new NetworkError(err);
    } finally {
      clearTimeout(timer);
    }
    let data = null;
    const text = await response.text().catch(() => "");
    if (text) {
      try {
        data = JSON.parse(text);
      } catch {
        data = text;
      }
    }
    if (!response.ok) throw new ApiError(response.status, detailOf(data, response.statusText || "error"), data);
    return { status: response.status, data };
  }

  queue(experimentId, n) {
    return this.request("GET", `/experiments/${experimentId}/queue?n=${n}`);
  }

  // strength: "much" or "slightly" where the experiment asks how much better; else left out.
  postLabel(assignmentId, choice, responseMs, answeredAt = null, strength = null) {
    const body = { assignment_id: assignmentId, choice, response_ms: responseMs };
    if (answeredAt) body.answered_at = answeredAt;
    if (strength) body.strength = strength;
    return this.request("POST", "/labels", body);
  }

  putLabel(labelId, choice, responseMs, strength = null) {
    const body = { choice, response_ms: responseMs };
    if (strength) body.strength = strength;
    return this.request("PUT", `/labels/${labelId}`, body);
  }

  deleteLabel(labelId) {
    return this.request("DELETE", `/labels/${labelId}`);
  }

  myLabels(experimentId, limit) {
    return this.request("GET", `/labels/mine?experiment_id=${experimentId}&limit=${limit}`);
  }
}
