// The service's JSON bodies, as the page reads them (service/api/schemas.py is the reference).
// Pose convention everywhere: query ≈ s * R @ cad + p (s = 1 unless "scale": "estimate").

export type Matrix3 = number[][]; // 3 x 3, rows
export type Vector3 = number[]; // 3
export type Matrix4 = number[][]; // 4 x 4 [[s R, p], [0, 1]]

/** A cloud on the wire: the raw little-endian bytes of an N x 3 array, base64. */
export interface WirePoints {
  dtype: "float32" | "float64";
  shape: [number, number];
  data: string;
}

export interface Health {
  status: string;
  version: string;
  extractor: string;
  extractors: Record<string, string>;
  categories: Record<string, number>;
}

export interface Decoded {
  n_points: number;
  points: WirePoints;
  source: string;
}

export interface DemoScan {
  category: string;
  cad_id: string;
  partial: boolean;
  seed: number;
  points: WirePoints;
  s: number;
  R: Matrix3;
  p: Vector3;
  T: Matrix4;
}

export interface ModelPoints {
  cad_id: string;
  category: string;
  n_points: number;
  points: WirePoints;
}

export interface CategoryChoice {
  chamfer: number;
  runner_up: string | null;
  runner_up_chamfer: number | null;
}

export interface Alternative {
  cad_id: string;
  retrieval_distance: number | null;
  status: "ok" | "failed";
  scd: number | null;
  s?: number | null;
  R?: Matrix3 | null;
  p?: Vector3 | null;
  T?: Matrix4 | null;
}

export interface OtherPose {
  s?: number;
  R: Matrix3;
  p: Vector3;
  T: Matrix4;
  scd: number;
}

export type Status = "ok" | "low_confidence" | "failed";

export interface RegisterAnswer {
  category: string;
  category_choice: CategoryChoice | null;
  cad_id: string;
  status: Status;
  reason: string;
  s?: number;
  R: Matrix3 | null;
  p: Vector3 | null;
  T: Matrix4 | null;
  scd: number | null;
  scd_before_refine: number | null;
  refined: boolean;
  used_symmetry: boolean;
  symmetry_classes: number;
  retrieval_distance: number | null;
  retrieval_margin: number | null;
  n_correspondences: number;
  n_inliers: number;
  inlier_ratio: number;
  alternatives: Alternative[];
  other_poses: OtherPose[];
  warnings: string[];
  timing_ms: Record<string, number>;
}

export interface RegisterBody {
  points: WirePoints;
  category?: string;
  top_k?: number;
  seed?: number;
  refine: boolean;
  up?: Vector3;
  scale?: "estimate";
}

export interface RetrieveHit {
  cad_id: string;
  distance: number;
  chamfer: number | null;
}

export interface RetrieveAnswer {
  category: string;
  category_choice: CategoryChoice | null;
  results: RetrieveHit[];
  warnings: string[];
  timing_ms: Record<string, number>;
}

export interface RetrieveBody {
  points: WirePoints;
  category?: string;
  k?: number;
  up?: Vector3;
  scale?: "estimate";
}

export interface ModelInfo {
  cad_id: string;
  category: string;
  source: string;
  n_points: number;
  symmetry_classes: number | null;
}

export interface ModelList {
  total: number;
  offset: number;
  limit: number;
  models: ModelInfo[];
}

export interface ModelWritten extends ModelInfo {
  result: "created" | "replaced";
  category_created: boolean;
}
