// The 3D view: named point-cloud layers, each one colour, shown or hidden, over a plain
// background. Frames are drawn on demand (a change of layers, camera or size), not in a loop:
// the page sits idle at no CPU cost. preserveDrawingBuffer keeps the last frame readable, for
// screenshots and the browser tests.
import {
  Box3,
  BufferGeometry,
  Color,
  Float32BufferAttribute,
  PerspectiveCamera,
  Points,
  PointsMaterial,
  Scene as ThreeScene,
  Sphere,
  Vector3,
  WebGLRenderer,
} from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

export const BACKGROUND = "#10151c";
const POINT_SIZE_PX = 3;
// "Reset view" looks from the front, a little from the right and above (the CAD frame's y up).
const VIEW_DIRECTION = new Vector3(0.55, 0.45, 1).normalize();

export class Scene {
  /** Why WebGL could not start; the view then stays empty and the rest of the page works. */
  readonly failure: string | null = null;
  private readonly renderer: WebGLRenderer | null = null;
  private readonly camera = new PerspectiveCamera(40, 1, 0.01, 100);
  private readonly scene = new ThreeScene();
  private readonly layers = new Map<string, Points<BufferGeometry, PointsMaterial>>();
  private readonly controls: OrbitControls;
  /** The camera is where resetView put it: a resize frames the layers again. */
  private framed = false;

  constructor(readonly canvas: HTMLCanvasElement) {
    try {
      this.renderer = new WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
      this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    } catch (err) {
      this.failure = `WebGL is not available, so the 3D view stays empty: ${String(err)}`;
    }
    this.scene.background = new Color(BACKGROUND);
    canvas.dataset.background = BACKGROUND; // for a reader of the pixels (the browser tests)
    this.camera.position.set(0, 0, 3);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener("change", () => this.render());
    this.controls.addEventListener("start", () => (this.framed = false));
    new ResizeObserver(() => this.resize()).observe(canvas);
  }

  /** Add or replace layer `key`: xyz (N * 3) in the query frame, drawn in `color`. */
  set(key: string, xyz: Float32Array, color: string, visible = true): void {
    this.remove(key);
    const geometry = new BufferGeometry();
    geometry.setAttribute("position", new Float32BufferAttribute(xyz, 3));
    const material = new PointsMaterial({ color, size: POINT_SIZE_PX, sizeAttenuation: false });
    const points = new Points(geometry, material);
    points.visible = visible;
    this.layers.set(key, points);
    this.scene.add(points);
    this.render();
  }

  has = (key: string): boolean => this.layers.has(key);
  isVisible = (key: string): boolean => this.layers.get(key)?.visible ?? false;

  setVisible(key: string, visible: boolean): void {
    const layer = this.layers.get(key);
    if (layer) layer.visible = visible;
    this.render();
  }

  hideAll(): void {
    for (const layer of this.layers.values()) layer.visible = false;
    this.render();
  }

  /** Remove the layers whose key passes `which` (all of them by default). */
  clear(which: (key: string) => boolean = () => true): void {
    for (const key of [...this.layers.keys()]) if (which(key)) this.remove(key);
    this.render();
  }

  /** Frame every visible layer: the camera looks at their bounding sphere's centre. */
  resetView(): void {
    const box = new Box3();
    for (const layer of this.layers.values()) if (layer.visible) box.expandByObject(layer);
    if (box.isEmpty()) return;
    this.framed = true;
    const sphere = box.getBoundingSphere(new Sphere());
    const radius = Math.max(sphere.radius, 1e-3);
    const half = (this.camera.fov * Math.PI) / 360; // half the vertical field of view
    const halfWidth = Math.atan(Math.tan(half) * this.camera.aspect);
    const dist = (1.1 * radius) / Math.sin(Math.min(half, halfWidth));
    this.camera.position.copy(sphere.center).addScaledVector(VIEW_DIRECTION, dist);
    this.camera.near = dist / 100;
    this.camera.far = dist * 10;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(sphere.center);
    this.controls.update();
    this.render();
  }

  render(): void {
    this.renderer?.render(this.scene, this.camera);
  }

  private remove(key: string): void {
    const layer = this.layers.get(key);
    if (!layer) return;
    this.scene.remove(layer);
    layer.geometry.dispose();
    layer.material.dispose();
    this.layers.delete(key);
  }

  private resize(): void {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (!this.renderer || w === 0 || h === 0) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    if (this.framed) this.resetView();
    else this.render();
  }
}
