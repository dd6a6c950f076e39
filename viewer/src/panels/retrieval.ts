// The ranked list of POST /retrieve; picking an entry previews that model.
import { byTestId, fixed, h } from "../dom";
import type { RetrieveAnswer } from "../types";

const HINT = "Press Retrieve to rank the catalog against the query. Click a model to preview it.";

export class RetrievalPanel {
  private readonly list = byTestId("retrieval-list");
  private readonly info = byTestId("retrieval-info");

  constructor(private readonly preview: (category: string, cadId: string) => void) {}

  clear(): void {
    this.list.replaceChildren();
    this.info.textContent = HINT;
  }

  show(answer: RetrieveAnswer): void {
    const runnerUp = answer.category_choice?.runner_up;
    const parts = [`${answer.results.length} of ${answer.category}`];
    if (runnerUp) parts.push(`runner-up ${runnerUp}`);
    parts.push(`best first, in ${fixed(answer.timing_ms.total, 1)} ms`);
    const warnings = answer.warnings.length ? ` Warnings: ${answer.warnings.join("; ")}` : "";
    this.info.textContent = `${parts.join(", ")}.${warnings}`;
    const items = answer.results.map((hit, i) => {
      const id = { "data-testid": `retrieval-${i}`, "data-cad-id": hit.cad_id };
      const button = h("button", { type: "button", class: "plain", ...id },
        h("strong", { text: hit.cad_id }),
        h("span", { text: `distance ${hit.distance.toFixed(4)}` }),
        h("span", { text: `chamfer ${fixed(hit.chamfer, 4)}` }));
      button.addEventListener("click", () => this.preview(answer.category, hit.cad_id));
      return h("li", {}, button);
    });
    this.list.replaceChildren(...items);
  }
}
