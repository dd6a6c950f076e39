// The typed client of the service's own API. Paths resolve against the page's parent folder
// (the page is /viewer/), so the page works unchanged behind a proxy that mounts the service
// under a root path.
import type {
  DemoScan,
  Decoded,
  Health,
  ModelList,
  ModelPoints,
  ModelWritten,
  RegisterAnswer,
  RegisterBody,
  RetrieveAnswer,
  RetrieveBody,
} from "./types";

type Query = Record<string, string | number | boolean | undefined>;

/** Any answer but a 2xx, or no answer at all (status 0, type network_error). */
export class ApiError extends Error {
  constructor(
    readonly status: number,
    readonly type: string,
    message: string,
    readonly requestId: string | null,
    readonly retryAfterS: number | null,
    readonly endpoint: string,
  ) {
    super(message);
    this.name = "ApiError";
  }
}

export class Api {
  /** Sent as X-API-Key when not empty; lives in this page's memory only. */
  key = "";

  constructor(private readonly root: URL) {}

  health = () => this.call<Health>("GET", "health");
  decode = (file: File) => this.call<Decoded>("POST", "points/decode", { form: fileForm(file) });
  demoScan = (query: Query) => this.call<DemoScan>("GET", "demo/scan", { query });
  register = (body: RegisterBody) => this.call<RegisterAnswer>("POST", "register", { json: body });
  retrieve = (body: RetrieveBody) => this.call<RetrieveAnswer>("POST", "retrieve", { json: body });
  models = (query: Query) => this.call<ModelList>("GET", "models", { query });

  modelPoints(cadId: string, category: string, maxPoints = 2048): Promise<ModelPoints> {
    const query = { category, max_points: maxPoints };
    return this.call("GET", `models/${encodeURIComponent(cadId)}/points`, { query });
  }

  addModel(cadId: string, category: string, file: File): Promise<ModelWritten> {
    const form = fileForm(file);
    form.append("cad_id", cadId);
    form.append("category", category);
    return this.call("POST", "models", { form });
  }

  deleteModel(cadId: string, category: string): Promise<void> {
    return this.call("DELETE", `models/${encodeURIComponent(cadId)}`, { query: { category } });
  }

  private async call<T>(
    method: string,
    path: string,
    opts: { query?: Query; json?: unknown; form?: FormData } = {},
  ): Promise<T> {
    const url = new URL(path, this.root);
    for (const [name, value] of Object.entries(opts.query ?? {})) {
      if (value !== undefined && value !== "") url.searchParams.set(name, String(value));
    }
    const headers: Record<string, string> = { Accept: "application/json" };
    if (this.key) headers["X-API-Key"] = this.key;
    let body: BodyInit | undefined = opts.form;
    if (opts.json !== undefined) {
      headers["Content-Type"] = "application/json";
      body = JSON.stringify(opts.json);
    }
    const endpoint = `${method} /${path}`;
    let res: Response;
    try {
      res = await fetch(url, { method, headers, body });
    } catch (err) {
      const why = err instanceof Error ? err.message : String(err);
      const message = `the service did not answer (${why}); is it running?`;
      throw new ApiError(0, "network_error", message, null, null, endpoint);
    }
    if (!res.ok) throw await errorOf(res, endpoint);
    if (res.status === 204) return undefined as T;
    try {
      return (await res.json()) as T;
    } catch {
      const message = `HTTP ${res.status} with a body that is not JSON`;
      throw new ApiError(res.status, "bad_response", message, null, null, endpoint);
    }
  }
}

function fileForm(file: File): FormData {
  const form = new FormData();
  form.append("file", file, file.name);
  return form;
}

/** The service's one error body, {"error": {"type", "message", "request_id"}}, as an ApiError;
 * anything else (a proxy's HTML page) keeps its status and a short excerpt. */
async function errorOf(res: Response, endpoint: string): Promise<ApiError> {
  const text = await res.text().catch(() => "");
  const retryAfter = retryAfterS(res.headers.get("Retry-After"));
  const requestId = res.headers.get("X-Request-ID");
  try {
    const detail = (JSON.parse(text) as { error?: Record<string, unknown> }).error;
    if (detail && typeof detail.message === "string") {
      const type = typeof detail.type === "string" ? detail.type : "http_error";
      const rid = typeof detail.request_id === "string" ? detail.request_id : requestId;
      return new ApiError(res.status, type, detail.message, rid, retryAfter, endpoint);
    }
  } catch {
    // not JSON: described below
  }
  const excerpt = text.replace(/<[^>]*>/g, " ").replace(/\s+/g, " ").trim().slice(0, 200);
  const message = `HTTP ${res.status} ${res.statusText}${excerpt ? `: ${excerpt}` : ""}`;
  return new ApiError(res.status, "http_error", message, requestId, retryAfter, endpoint);
}

/** Retry-After as seconds: a number of seconds or an HTTP date. */
function retryAfterS(value: string | null): number | null {
  if (value === null) return null;
  const seconds = Number(value);
  if (Number.isFinite(seconds)) return Math.max(0, seconds);
  const when = Date.parse(value);
  return Number.isNaN(when) ? null : Math.max(0, Math.ceil((when - Date.now()) / 1000));
}
