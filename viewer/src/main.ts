// The page's wiring: where the query comes from, what each button asks the service, and what
// the 3D view and the panels show of the answers.
import { Api } from "./api";
import { byTestId, fixed } from "./dom";
import { AnswerPanel, type TruthError } from "./panels/answer";
import { CatalogPanel } from "./panels/catalog";
import { ErrorBanner } from "./panels/errors";
import { LayerList, type LayerRow, type Runner } from "./panels/layers";
import { RetrievalPanel } from "./panels/retrieval";
import { TryPanel } from "./panels/try";
import { decodePoints, encodePoints } from "./points";
import { applyPose, distance, rotationErrorDeg } from "./pose";
import { Scene } from "./scene";
import type { DemoScan, Matrix3, RegisterAnswer, Vector3 } from "./types";

// Distinct hues, so that each layer can be told apart on screen (and by the browser tests).
const COLORS = { query: "#ff8c1a", cad: "#19d3ff", truth: "#3ddc5a", preview: "#f0f0f0" };
const ALTERNATIVE_COLORS = ["#ff3df0", "#9a6bff", "#ff4f4f", "#ffb3e6"];
const POSE_COLORS = ["#ffe14d", "#b8ff3d", "#c9a27a"];

/** What the browser tests wait on; they read the answers from the page itself. */
interface ViewerState {
  ready: boolean;
  busy: boolean;
  lastRegister: RegisterAnswer | null;
  lastScan: DemoScan | null;
}

declare global {
  interface Window {
    corsairViewer: ViewerState;
  }
}

/** The cloud shown and sent: what the service decoded or scanned, unchanged. */
interface Query {
  xyz: Float32Array; // N * 3, query frame
  source: string;
  scan: DemoScan | null;
}

const state: ViewerState = { ready: false, busy: false, lastRegister: null, lastScan: null };
window.corsairViewer = state;
const api = new Api(new URL("../", location.href)); // the page is <root>/viewer/
const errors = new ErrorBanner();
const scene = new Scene(byTestId<HTMLCanvasElement>("canvas"));
const cadCache = new Map<string, Promise<Float32Array>>();
let pending = 0;
let query: Query | null = null;
let answer: RegisterAnswer | null = null;
let previewed: { category: string; cadId: string } | null = null;

/** Run one user action: busy meanwhile, and any failure in the banner. */
const run: Runner = async (doing, action) => {
  pending++;
  setBusy(true);
  errors.clear();
  try {
    await action();
  } catch (err) {
    errors.show(err, doing);
  } finally {
    await painted();
    setBusy(--pending > 0);
  }
};

const layers = new LayerList(scene, run);
const answerPanel = new AnswerPanel();
const showPreview = (category: string, cadId: string) =>
  void run(`Preview ${cadId}`, () => preview(category, cadId));
const retrieval = new RetrievalPanel(showPreview);
const catalog = new CatalogPanel(api, run, {
  preview: showPreview,
  changed: async () => {
    cadCache.clear();
    await loadHealth();
  },
});
const tryPanel = new TryPanel({
  file: (file) => void run(`Load ${file.name}`, () => loadFile(file)),
  demo: () => void run("Demo scan", demoScan),
  register: () => void run("Register", register),
  retrieve: () => void run("Retrieve", retrieve),
});

function setBusy(busy: boolean): void {
  state.busy = busy;
  document.body.classList.toggle("busy", busy);
  for (const b of document.querySelectorAll<HTMLButtonElement>("button.act")) b.disabled = busy;
}

/** After the next frame's layout and its resize observers (the view re-fits a resized canvas)
 * have run, so that "not busy" means the page shows the outcome; a hidden tab, which draws no
 * frames, waits a moment instead. */
function painted(): Promise<void> {
  return new Promise((resolve) => {
    requestAnimationFrame(() => requestAnimationFrame(() => resolve()));
    setTimeout(resolve, 250);
  });
}

/** A catalog model's points in its CAD frame, fetched once (until the catalog changes). */
function cadPoints(category: string, cadId: string): Promise<Float32Array> {
  const key = `${category}/${cadId}`;
  let found = cadCache.get(key);
  if (!found) {
    found = api.modelPoints(cadId, category).then((m) => decodePoints(m.points));
    found.catch(() => cadCache.delete(key));
    cadCache.set(key, found);
  }
  return found;
}

async function posed(category: string, cadId: string, R: Matrix3, p: Vector3, s = 1) {
  return applyPose(await cadPoints(category, cadId), R, p, s);
}

async function loadHealth(): Promise<void> {
  const health = await api.health();
  tryPanel.setCategories(health.categories);
  catalog.setCategories(health.categories);
  const cats = Object.entries(health.categories).map(([c, n]) => `${c} ${n}`);
  const info = [`corsair ${health.version}`, cats.join(", ") || "no models", health.extractor];
  byTestId("service-info").textContent = info.join(" · ");
}

async function loadFile(file: File): Promise<void> {
  const decoded = await api.decode(file); // sent once: the decoded points are then reused
  setQuery({ xyz: decodePoints(decoded.points), source: decoded.source, scan: null });
}

async function demoScan(): Promise<void> {
  const o = tryPanel.options();
  const query = { category: o.category, partial: o.partial, seed: o.seed, scale: o.scanSize };
  const scan = await api.demoScan(query);
  const size = scan.s === 1 ? "" : `, ${scan.s}x its size`;
  const how = `${scan.category}${scan.partial ? ", partial view" : ""}${size}, seed ${scan.seed}`;
  setQuery({ xyz: decodePoints(scan.points), source: `demo scan of ${scan.cad_id} (${how})`, scan });
}

function setQuery(q: Query): void {
  query = q;
  answer = previewed = null;
  state.lastScan = q.scan;
  scene.clear();
  scene.set("query", q.xyz, COLORS.query);
  tryPanel.showQuery(q.source, q.xyz.length / 3);
  answerPanel.clear();
  retrieval.clear();
  showLayers();
  scene.resetView();
}

function needQuery(): Query {
  if (!query) throw new Error("Load a point cloud or take a demo scan first");
  return query;
}

async function register(): Promise<void> {
  const q = needQuery();
  const o = tryPanel.options();
  const a = await api.register({
    points: encodePoints(q.xyz),
    category: o.category,
    top_k: o.topK,
    seed: o.seed,
    refine: o.refine,
    up: o.up,
    scale: o.scale === "estimate" ? "estimate" : undefined,
  });
  answer = state.lastRegister = a;
  previewed = null;
  scene.clear((key) => key !== "query");
  scene.setVisible("query", true);
  answerPanel.show(a, truthError(a, q.scan)); // before the CAD points: shown even if they fail
  if (a.R && a.p) scene.set("cad", await posed(a.category, a.cad_id, a.R, a.p, a.s), COLORS.cad);
  showLayers();
  scene.resetView();
}

async function retrieve(): Promise<void> {
  const q = needQuery();
  const o = tryPanel.options();
  const scale = o.scale === "estimate" ? ("estimate" as const) : undefined;
  const body = { points: encodePoints(q.xyz), category: o.category, k: o.topK, up: o.up, scale };
  retrieval.show(await api.retrieve(body));
}

/** Show a catalog model alone, in its own (CAD) frame; the other layers stay a tick away. */
async function preview(category: string, cadId: string): Promise<void> {
  const xyz = await cadPoints(category, cadId);
  previewed = { category, cadId };
  scene.hideAll();
  scene.set("preview", xyz, COLORS.preview);
  showLayers();
  scene.resetView();
}

function truthError(a: RegisterAnswer, scan: DemoScan | null): TruthError | null {
  if (!scan || !a.R || !a.p) return null;
  return {
    rotationDeg: rotationErrorDeg(a.R, scan.R),
    translation: distance(a.p, scan.p),
    scanCadId: a.cad_id === scan.cad_id ? null : scan.cad_id,
    scale: (a.s ?? 1) === 1 && scan.s === 1 ? null : Math.abs((a.s ?? 1) / scan.s - 1),
  };
}

/** The rows beside the view, from the query, the answer and the preview. */
function showLayers(): void {
  const rows: LayerRow[] = [];
  if (query) {
    const note = `${query.xyz.length / 3} points`;
    rows.push({ key: "query", testid: "layer-query", label: "query", color: COLORS.query, note });
  }
  if (answer?.R) {
    const label = answer.cad_id;
    rows.push({ key: "cad", testid: "layer-cad", label, color: COLORS.cad, note: "registered" });
  }
  const scan = query?.scan;
  if (scan) {
    const load = () => posed(scan.category, scan.cad_id, scan.R, scan.p, scan.s);
    const row = { key: "truth", testid: "layer-truth", label: scan.cad_id, color: COLORS.truth };
    rows.push({ ...row, note: "true pose", load });
  }
  if (previewed) {
    const label = previewed.cadId;
    rows.push({ key: "preview", testid: "layer-preview", label, color: COLORS.preview, note: "CAD frame" });
  }
  layers.show(byTestId("layers"), rows);
  layers.show(byTestId("alternatives"), answer ? alternativeRows(answer) : []);
  layers.show(byTestId("other-poses"), answer ? otherPoseRows(answer) : []);
  byTestId("view-caption").textContent = caption();
}

function alternativeRows(a: RegisterAnswer): LayerRow[] {
  return a.alternatives.map((alt, i) => {
    const { R, p } = alt;
    const color = ALTERNATIVE_COLORS[i % ALTERNATIVE_COLORS.length];
    const row = { key: `alt-${i}`, testid: `alt-${i}`, label: alt.cad_id, color };
    if (!R || !p) {
      const note = alt.status === "failed" ? "failed: no pose" : "no pose in the answer";
      return { ...row, disabled: true, note };
    }
    const load = () => posed(a.category, alt.cad_id, R, p, alt.s ?? 1);
    return { ...row, load, note: `SCD ${fixed(alt.scd, 5)}` };
  });
}

function otherPoseRows(a: RegisterAnswer): LayerRow[] {
  return a.other_poses.map((pose, i) => ({
    key: `pose-${i}`,
    testid: `pose-${i}`,
    label: `pose ${i + 2}`,
    color: POSE_COLORS[i % POSE_COLORS.length],
    note: `SCD ${pose.scd.toFixed(5)}`,
    load: () => posed(a.category, a.cad_id, pose.R, pose.p, pose.s),
  }));
}

function caption(): string {
  if (scene.failure) return scene.failure;
  if (previewed) return `${previewed.cadId} in its CAD frame (y up); tick the query to show it again`;
  if (!query) return "Load a point cloud or take a demo scan";
  return "Drag to orbit, scroll to zoom, right-drag to pan";
}

byTestId("reset-view").addEventListener("click", () => scene.resetView());
// A failure outside the actions (a bug) still reaches the banner, not only the console.
window.addEventListener("error", (e) => errors.show(e.error ?? e.message, "The page"));
window.addEventListener("unhandledrejection", (e) => errors.show(e.reason, "The page"));
byTestId("view-caption").textContent = caption();
void run("Connect to the service", async () => {
  await loadHealth();
  await catalog.refresh();
}).then(() => {
  if (scene.failure) errors.show(new Error(scene.failure), "3D view");
  state.ready = true;
});
