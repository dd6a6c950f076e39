// "Try it": where the query comes from (a file, a demo scan) and the request's options.
import { byTestId } from "../dom";

export interface Options {
  category?: string; // undefined: category-free, every category is searched
  topK: number;
  seed: number;
  refine: boolean;
  up?: number[];
  partial: boolean;
  scale: "fixed" | "estimate";
  scanSize: number; // the demo scan's size, times its model's
}

export interface TryHandlers {
  file(file: File): void;
  demo(): void;
  register(): void;
  retrieve(): void;
}

const UP: Record<string, number[] | undefined> = { none: undefined, "+y": [0, 1, 0], "+z": [0, 0, 1] };

export class TryPanel {
  private readonly category = byTestId<HTMLSelectElement>("category");
  private readonly topK = byTestId<HTMLInputElement>("top-k");
  private readonly seed = byTestId<HTMLInputElement>("seed");
  private readonly refine = byTestId<HTMLInputElement>("refine");
  private readonly partial = byTestId<HTMLInputElement>("partial");
  private readonly up = byTestId<HTMLSelectElement>("up");
  private readonly scale = byTestId<HTMLSelectElement>("scale");
  private readonly scanSize = byTestId<HTMLInputElement>("scan-size");
  private readonly upCustom = byTestId("up-custom");

  constructor(on: TryHandlers) {
    const input = byTestId<HTMLInputElement>("file-input");
    input.addEventListener("change", () => {
      const file = input.files?.[0];
      input.value = ""; // choosing the same file again is a new change
      if (file) on.file(file);
    });
    const zone = byTestId("drop-zone");
    zone.addEventListener("dragover", (e) => {
      e.preventDefault();
      zone.classList.add("over");
    });
    zone.addEventListener("dragleave", () => zone.classList.remove("over"));
    zone.addEventListener("drop", (e) => {
      e.preventDefault();
      zone.classList.remove("over");
      const file = e.dataTransfer?.files[0];
      if (file) on.file(file);
    });
    // A file dropped beside the zone is ignored, rather than opened in place of the page.
    for (const type of ["dragover", "drop"]) window.addEventListener(type, (e) => e.preventDefault());
    this.up.addEventListener("change", () => (this.upCustom.hidden = this.up.value !== "custom"));
    byTestId("demo-scan").addEventListener("click", () => on.demo());
    byTestId("register").addEventListener("click", () => on.register());
    byTestId("retrieve").addEventListener("click", () => on.retrieve());
  }

  /** The options as entered; an Error naming the field when one is not valid. */
  options(): Options {
    const topK = integer(this.topK, "top_k", 1);
    const seed = integer(this.seed, "seed", 0);
    let up = UP[this.up.value];
    if (this.up.value === "custom") {
      up = ["up-x", "up-y", "up-z"].map((id) => byTestId<HTMLInputElement>(id).valueAsNumber);
      if (!up.every(Number.isFinite)) throw new Error("up: enter three numbers");
    }
    const category = this.category.value || undefined;
    const scale = this.scale.value === "estimate" ? "estimate" : "fixed";
    const scanSize = this.scanSize.valueAsNumber;
    if (!(scanSize >= 0.1 && scanSize <= 10)) throw new Error("scan size must be between 0.1 and 10");
    const partial = this.partial.checked;
    return { category, topK, seed, refine: this.refine.checked, up, partial, scale, scanSize };
  }

  /** Fill the category select from GET /health, keeping the choice when it still exists. */
  setCategories(counts: Record<string, number>): void {
    fillCategories(this.category, counts, "any (category-free)");
  }

  showQuery(description: string, nPoints: number): void {
    byTestId("query-info").textContent = description;
    byTestId("n-points").textContent = String(nPoints);
  }
}

function integer(input: HTMLInputElement, name: string, min: number): number {
  const value = input.valueAsNumber;
  if (!Number.isInteger(value) || value < min) {
    throw new Error(`${name} must be an integer ≥ ${min}`);
  }
  return value;
}

/** A category select: the first option (value "") is `anyLabel`, then one per category. */
export function fillCategories(
  select: HTMLSelectElement,
  counts: Record<string, number>,
  anyLabel: string,
): void {
  const chosen = select.value;
  select.replaceChildren(new Option(anyLabel, ""));
  for (const name of Object.keys(counts).sort()) select.add(new Option(`${name} (${counts[name]})`, name));
  select.value = chosen in counts ? chosen : "";
}
