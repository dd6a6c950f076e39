// The error banner: every failure of the page shows here, the API's message first.
import { ApiError } from "../api";
import { byTestId } from "../dom";

export class ErrorBanner {
  private readonly banner = byTestId("error-banner");
  private readonly message = byTestId("error");
  private readonly detail = byTestId("error-detail");

  constructor() {
    byTestId("error-dismiss").addEventListener("click", () => this.clear());
  }

  /** Show `err`, which happened while `doing` ("Register", "Add model"). */
  show(err: unknown, doing: string): void {
    if (err instanceof ApiError) {
      this.message.textContent = err.message;
      this.message.dataset.status = String(err.status);
      this.message.dataset.type = err.type;
      const parts = [`${doing}: ${err.endpoint}`, err.type];
      parts.push(err.status ? `HTTP ${err.status}` : "no HTTP answer");
      if (err.retryAfterS !== null) parts.push(`retry after ${err.retryAfterS} s`);
      if (err.requestId) parts.push(`request ${err.requestId}`);
      this.detail.textContent = parts.join(" · ");
    } else {
      this.message.textContent = err instanceof Error ? err.message : String(err);
      this.message.dataset.status = "client";
      this.message.dataset.type = err instanceof Error ? err.name : "error";
      this.detail.textContent = `${doing} · an error in the page, not an answer of the service`;
    }
    this.banner.hidden = false;
  }

  clear(): void {
    this.banner.hidden = true;
    this.message.textContent = this.detail.textContent = "";
    delete this.message.dataset.status;
    delete this.message.dataset.type;
  }
}
