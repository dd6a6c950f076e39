// The CAD catalog: GET /models a page at a time, a preview per model, and the writes
// (POST /models, DELETE /models/{cad_id}), which need the API key when the service has one.
import type { Api } from "../api";
import { byTestId, h } from "../dom";
import type { ModelInfo } from "../types";
import type { Runner } from "./layers";
import { fillCategories } from "./try";

const CONFIRM_MS = 4000; // how long a Delete button waits for its confirming second click

export interface CatalogHooks {
  preview(category: string, cadId: string): void;
  /** After a write: the categories and the cached model points may have changed. */
  changed(): Promise<void>;
}

export class CatalogPanel {
  private readonly category = byTestId<HTMLSelectElement>("catalog-category");
  private readonly limit = byTestId<HTMLInputElement>("catalog-limit");
  private readonly prev = byTestId<HTMLButtonElement>("catalog-prev");
  private readonly next = byTestId<HTMLButtonElement>("catalog-next");
  private readonly list = byTestId("catalog-list");
  private offset = 0;
  private total = 0;

  constructor(
    private readonly api: Api,
    private readonly run: Runner,
    private readonly hooks: CatalogHooks,
  ) {
    const fromStart = () => ((this.offset = 0), void this.run("List models", () => this.refresh()));
    this.category.addEventListener("change", fromStart);
    this.limit.addEventListener("change", fromStart);
    this.prev.addEventListener("click", () => this.page(-1));
    this.next.addEventListener("click", () => this.page(+1));
    const key = byTestId<HTMLInputElement>("api-key");
    key.addEventListener("input", () => (api.key = key.value.trim()));
    byTestId("api-key-form").addEventListener("submit", (e) => e.preventDefault());
    const form = byTestId<HTMLFormElement>("add-model-form");
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      void this.run("Add model", () => this.add(form));
    });
  }

  setCategories(counts: Record<string, number>): void {
    fillCategories(this.category, counts, "all categories");
    const options = Object.keys(counts).map((c) => h("option", { value: c }));
    byTestId("known-categories").replaceChildren(...options);
  }

  /** Load the current page. */
  async refresh(): Promise<void> {
    const limit = this.pageSize();
    const query = { category: this.category.value || undefined, offset: this.offset, limit };
    let page = await this.api.models(query);
    if (page.models.length === 0 && page.total > 0 && this.offset > 0) {
      this.offset = Math.max(0, page.total - limit); // the last page shrank away under a delete
      page = await this.api.models({ ...query, offset: this.offset });
    }
    this.total = page.total;
    const rows = page.models.map((m) => this.row(m));
    if (!rows.length) rows.push(h("tr", {}, h("td", { colspan: 6, class: "none", text: "no models" })));
    this.list.replaceChildren(...rows);
    const shown = page.models.length ? `${this.offset + 1}–${this.offset + page.models.length}` : "0";
    byTestId("catalog-page").textContent = `${shown} of ${page.total}`;
    this.prev.disabled = this.offset === 0;
    this.next.disabled = this.offset + limit >= page.total;
  }

  private page(step: number): void {
    const limit = this.pageSize();
    this.offset = Math.max(0, Math.min(this.offset + step * limit, Math.max(0, this.total - 1)));
    void this.run("List models", () => this.refresh());
  }

  /** The page size entered, within GET /models' 1-1000 (10 when none is). */
  private pageSize(): number {
    return Math.max(1, Math.min(1000, Math.round(this.limit.valueAsNumber) || 10));
  }

  private row(m: ModelInfo): HTMLTableRowElement {
    const preview = h("button", { type: "button", "data-testid": `preview-${m.cad_id}` }, "Preview");
    preview.addEventListener("click", () => this.hooks.preview(m.category, m.cad_id));
    const danger = { type: "button", class: "danger", "data-testid": `delete-${m.cad_id}` };
    const remove = h("button", danger, "Delete");
    remove.addEventListener("click", () => this.remove(m, remove));
    return h("tr", { "data-testid": `model-${m.cad_id}`, "data-category": m.category },
      h("td", { text: m.cad_id }),
      h("td", { text: m.category }),
      h("td", { text: m.n_points }),
      h("td", { text: m.symmetry_classes ?? "—" }),
      h("td", { class: "source", text: m.source, title: m.source }),
      h("td", { class: "actions" }, preview, remove));
  }

  /** The first click arms the button, a second one within CONFIRM_MS deletes. */
  private remove(m: ModelInfo, button: HTMLButtonElement): void {
    if (button.dataset.armed !== "true") {
      button.dataset.armed = "true";
      button.textContent = "Confirm delete";
      setTimeout(() => ((button.dataset.armed = "false"), (button.textContent = "Delete")), CONFIRM_MS);
      return;
    }
    void this.run(`Delete ${m.cad_id}`, async () => {
      await this.api.deleteModel(m.cad_id, m.category);
      await this.hooks.changed();
      await this.refresh();
    });
  }

  private async add(form: HTMLFormElement): Promise<void> {
    const cadId = byTestId<HTMLInputElement>("add-model-cad-id").value.trim();
    const category = byTestId<HTMLInputElement>("add-model-category").value.trim();
    const file = byTestId<HTMLInputElement>("add-model-file").files?.[0];
    const result = byTestId("add-model-result");
    result.textContent = "";
    if (!file) throw new Error("Add model: choose the model's file");
    const written = await this.api.addModel(cadId, category, file);
    const created = written.category_created ? ", a new category" : "";
    const where = `${written.cad_id} in ${written.category}${created}`;
    result.textContent = `${written.result} ${where}: ${written.n_points} points stored`;
    form.reset();
    await this.hooks.changed();
    await this.refresh();
  }
}
