// The answer of POST /register: status, quality figures, warnings, stage timings and T.
import { byTestId, fixed, h } from "../dom";
import { poseJson, poseNumpy } from "../pose";
import type { RegisterAnswer } from "../types";

// The pipeline's stages in the order they run (docs/architecture.md); total is shown apart.
const STAGES = ["encode", "retrieve", "rerank", "match", "ransac", "verify", "refine"];

/** The answer's error against a demo scan's true pose. */
export interface TruthError {
  rotationDeg: number;
  translation: number;
  /** The scan's model, when the answer registered another one; else null. */
  scanCadId: string | null;
  /** |s / true s - 1| when either is not 1; else null. */
  scale: number | null;
}

export class AnswerPanel {
  private readonly root = byTestId("answer");
  private readonly copyResult = byTestId("copy-result");
  private readonly fallback = byTestId<HTMLTextAreaElement>("copy-fallback");

  constructor() {
    byTestId("copy-t-json").addEventListener("click", () => this.copy("t-json"));
    byTestId("copy-t-numpy").addEventListener("click", () => this.copy("t-numpy"));
  }

  clear(): void {
    this.root.hidden = true;
    byTestId("answer-empty").hidden = false;
  }

  show(a: RegisterAnswer, truth: TruthError | null): void {
    const status = byTestId("status");
    status.textContent = a.status;
    status.className = `badge ${a.status}`;
    text("reason", a.reason);
    text("cad-id", a.cad_id);
    text("answer-category", a.category);
    const c = a.category_choice;
    const chamfers = c ? `${fixed(c.runner_up_chamfer, 4)} vs ${fixed(c.chamfer, 4)}` : "";
    text("category-choice", c?.runner_up ? `runner-up ${c.runner_up} (${chamfers})` : "");
    text("scd", fixed(a.scd, 5)); // scd.toFixed(5): the tests compare it with the API's
    text("inlier-ratio", `${a.inlier_ratio.toFixed(3)} (${a.n_inliers} / ${a.n_correspondences})`);
    text("margin", a.retrieval_margin === null ? "— (cad_id given)" : a.retrieval_margin.toFixed(5));
    const matching = a.used_symmetry ? `symmetric parts (G = ${a.symmetry_classes})` : "";
    const from = [matching || "unconstrained matching"];
    if (a.refined) from.push(`ICP polish (SCD ${fixed(a.scd_before_refine, 5)} before)`);
    text("pose-notes", from.join(", "));
    const scaled = a.s !== undefined && a.s !== 1;
    byTestId("s-label").hidden = byTestId("s").hidden = !scaled;
    text("s", scaled ? `${fixed(a.s ?? 1, 4)} (query ≈ s · R · cad + p)` : "");
    this.showTruth(truth);
    const warnings = a.warnings.map((w) => h("li", { text: w }));
    if (!warnings.length) warnings.push(h("li", { class: "none", text: "none" }));
    byTestId("warnings").replaceChildren(...warnings);
    this.showTimings(a.timing_ms);
    text("t-json", a.T ? poseJson(a.T) : "no pose (status failed)");
    text("t-numpy", a.T ? poseNumpy(a.T) : "");
    for (const id of ["copy-t-json", "copy-t-numpy"]) byTestId<HTMLButtonElement>(id).disabled = !a.T;
    this.copyResult.textContent = "";
    this.fallback.hidden = true;
    byTestId("answer-empty").hidden = true;
    this.root.hidden = false;
  }

  private showTruth(truth: TruthError | null): void {
    byTestId("gt-label").hidden = byTestId("gt-error").hidden = !truth;
    if (!truth) return;
    const other = truth.scanCadId ? ` (the scan is of ${truth.scanCadId})` : "";
    const rotation = h("span", { "data-testid": "gt-rotation", text: truth.rotationDeg.toFixed(2) });
    const shift = h("span", { "data-testid": "gt-translation", text: truth.translation.toFixed(4) });
    const parts: (Node | string)[] = ["rotation ", rotation, "°, translation ", shift];
    if (truth.scale !== null) {
      const scale = h("span", { "data-testid": "gt-scale", text: (100 * truth.scale).toFixed(1) });
      parts.push(", scale ", scale, "%");
    }
    byTestId("gt-error").replaceChildren(...parts, other);
  }

  /** One bar per stage, its length a share of the total. */
  private showTimings(timing: Record<string, number>): void {
    const total = timing.total ?? Object.values(timing).reduce((s, v) => s + v, 0);
    const others = Object.keys(timing).filter((s) => s !== "total" && !STAGES.includes(s));
    const names = [...STAGES.filter((s) => s in timing), ...others];
    const rows = names.map((name) => {
      const ms = timing[name];
      const bar = h("span", { class: "bar" });
      bar.style.width = `${total > 0 ? Math.min(100, (100 * ms) / total).toFixed(1) : 0}%`;
      return h("div", { class: "bar-row", "data-testid": `timing-${name}`, "data-ms": ms },
        h("span", { class: "name", text: name }),
        h("span", { class: "track" }, bar),
        h("span", { class: "ms", text: `${ms.toFixed(1)} ms` }));
    });
    byTestId("timings").replaceChildren(...rows);
    text("timing-total", `total ${total.toFixed(1)} ms`);
  }

  /** Copy a <pre>'s text; where the clipboard is refused (a page not served over https),
   * the text is selected in a textarea instead, for Ctrl+C. */
  private async copy(testid: string): Promise<void> {
    const value = byTestId(testid).textContent ?? "";
    this.copyResult.textContent = "";
    try {
      await navigator.clipboard.writeText(value);
      this.fallback.hidden = true;
      this.copyResult.textContent = "copied";
    } catch {
      this.fallback.value = value;
      this.fallback.hidden = false;
      this.fallback.select();
      this.copyResult.textContent = "press Ctrl+C to copy";
    }
  }
}

function text(testid: string, value: string): void {
  byTestId(testid).textContent = value;
}
