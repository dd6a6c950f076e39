// The checkbox lists beside the 3D view: one row per layer, with its colour. A row may name a
// layer that is not loaded yet (an alternative's CAD points): ticking it loads it once.
import { h } from "../dom";
import type { Scene } from "../scene";

export type Runner = (doing: string, action: () => Promise<void>) => Promise<void>;

export interface LayerRow {
  key: string; // the scene's layer
  testid: string; // the checkbox's
  label: string;
  color: string;
  note?: string;
  /** How to make the layer when it is not in the scene yet. */
  load?: () => Promise<Float32Array>;
  /** Shown, without a checkbox: e.g. an alternative that has no pose. */
  disabled?: boolean;
}

export class LayerList {
  private readonly boxes = new Map<HTMLElement, Map<string, HTMLInputElement>>();

  constructor(
    private readonly scene: Scene,
    private readonly run: Runner,
  ) {}

  /** Replace the rows of `list`, one of the lists beside the view. */
  show(list: HTMLElement, rows: LayerRow[]): void {
    const boxes = new Map<string, HTMLInputElement>();
    this.boxes.set(list, boxes);
    const items = rows.map((row) => this.item(row, boxes));
    list.replaceChildren(...(items.length ? items : [h("li", { class: "none", text: "none" })]));
  }

  /** Tick each box whose layer is visible, after the scene's layers changed. */
  sync(): void {
    for (const boxes of this.boxes.values()) {
      for (const [key, box] of boxes) box.checked = this.scene.isVisible(key);
    }
  }

  private item(row: LayerRow, boxes: Map<string, HTMLInputElement>): HTMLLIElement {
    const swatch = h("span", { class: "swatch", "data-color": row.color });
    swatch.style.background = row.color; // the CSSOM, which a CSP without 'unsafe-inline' allows
    const note = row.note ? h("small", { text: row.note }) : "";
    const title = row.note ? `${row.label}: ${row.note}` : row.label;
    const props = { "data-testid": `${row.testid}-row`, title };
    if (row.disabled) return h("li", { ...props, class: "disabled" }, swatch, row.label, " ", note);
    const checked = this.scene.isVisible(row.key);
    const box = h("input", { type: "checkbox", "data-testid": row.testid, checked });
    box.addEventListener("change", () => this.toggle(row, box));
    boxes.set(row.key, box);
    return h("li", props, h("label", {}, box, swatch, row.label, " ", note));
  }

  private toggle(row: LayerRow, box: HTMLInputElement): void {
    const load = row.load;
    if (this.scene.has(row.key) || !box.checked || !load) {
      this.scene.setVisible(row.key, box.checked);
      return;
    }
    void this.run(`Show ${row.label}`, async () => {
      try {
        this.scene.set(row.key, await load(), row.color, box.checked);
      } catch (err) {
        box.checked = false;
        throw err;
      }
    });
  }
}
