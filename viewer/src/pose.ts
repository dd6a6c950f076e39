// Poses as the service answers them: query ≈ s * R @ cad + p, R 3 x 3 (rows), p 3, T 4 x 4.
import type { Matrix3, Matrix4, Vector3 } from "./types";

/** cad points (N * 3) moved into the query frame: s * R @ x + p for each point x. */
export function applyPose(xyz: Float32Array, R: Matrix3, p: Vector3, s = 1): Float32Array {
  const out = new Float32Array(xyz.length);
  for (let i = 0; i < xyz.length; i += 3) {
    const x = s * xyz[i], y = s * xyz[i + 1], z = s * xyz[i + 2];
    for (let r = 0; r < 3; r++) out[i + r] = R[r][0] * x + R[r][1] * y + R[r][2] * z + p[r];
  }
  return out;
}

/** Geodesic angle between two rotations, degrees: acos((trace(Aᵀ B) - 1) / 2). */
export function rotationErrorDeg(A: Matrix3, B: Matrix3): number {
  let trace = 0;
  for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) trace += A[r][c] * B[r][c];
  const cos = Math.min(1, Math.max(-1, (trace - 1) / 2));
  return (Math.acos(cos) * 180) / Math.PI;
}

export function distance(a: Vector3, b: Vector3): number {
  return Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
}

/** T as JSON, one row a line; numbers in full (shortest round-trip) precision. */
export function poseJson(T: Matrix4): string {
  return `[\n${T.map((row) => `  ${JSON.stringify(row).replace(/,/g, ", ")}`).join(",\n")}\n]`;
}

/** T as a numpy literal, ready to paste after `import numpy as np`. */
export function poseNumpy(T: Matrix4): string {
  const rows = T.map((row) => `[${row.map((v) => String(v)).join(", ")}]`);
  return `np.array([${rows.join(",\n          ")}])`;
}
