// Clouds on the wire (service/api/points.py): the little-endian bytes of an N x 3 array, base64.
// Read and written through a DataView, so the byte order is the wire's on any machine.
import type { WirePoints } from "./types";

/** xyz (N * 3) float32, row-major. */
export function decodePoints(wire: WirePoints): Float32Array {
  const [n, cols] = wire.shape;
  if (cols !== 3) throw new Error(`points shape must be [N, 3]; got [${n}, ${cols}]`);
  const binary = atob(wire.data);
  const bytes = new Uint8Array(binary.length);
  for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
  const size = wire.dtype === "float64" ? 8 : 4;
  if (bytes.length !== n * 3 * size) {
    throw new Error(`points data holds ${bytes.length} bytes; [${n}, 3] ${wire.dtype} needs ${n * 3 * size}`);
  }
  const view = new DataView(bytes.buffer);
  const out = new Float32Array(n * 3);
  for (let i = 0; i < out.length; i++) {
    out[i] = size === 8 ? view.getFloat64(8 * i, true) : view.getFloat32(4 * i, true);
  }
  return out;
}

/** The float32 base64 form of xyz: the same bytes as the decoded answer it came from. */
export function encodePoints(xyz: Float32Array): WirePoints {
  const view = new DataView(new ArrayBuffer(xyz.length * 4));
  for (let i = 0; i < xyz.length; i++) view.setFloat32(4 * i, xyz[i], true);
  const bytes = new Uint8Array(view.buffer);
  let binary = "";
  const chunk = 0x8000; // String.fromCharCode takes its bytes as arguments: a bounded number
  for (let i = 0; i < bytes.length; i += chunk) {
    binary += String.fromCharCode(...bytes.subarray(i, i + chunk));
  }
  return { dtype: "float32", shape: [xyz.length / 3, 3], data: btoa(binary) };
}
