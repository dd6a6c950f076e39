"""The published numbers of CORSAIR (IROS 2021), Tables I-III, copied from the paper's LaTeX
source: reference rows, measured on the authors' data with learned features on a GPU, not here."""

LABEL = "paper (their data, learned features, GPU)"

# Table I, ShapeNet: % of pairs with RRE <= 5/15/45 deg, RTE <= 0.03/0.05/0.10.
TABLE1 = {
    "chair": {
        "FPFH": (1.4, 7.8, 18.5, 2.0, 10.7, 25.8),
        "FCGF": (41.0, 86.1, 96.1, 32.2, 83.8, 96.0),
        "CORSAIR": (62.3, 92.1, 98.1, 48.5, 90.2, 97.7),
    },
    "table": {
        "FPFH": (3.8, 18.2, 34.4, 3.0, 14.9, 32.5),
        "FCGF": (25.4, 62.7, 78.4, 24.9, 63.8, 80.5),
        "CORSAIR": (54.5, 74.8, 82.7, 46.0, 77.0, 85.0),
    },
}

# Table II, Scan2CAD (real scans): % with RRE <= 5/15/45 deg, RTE <= 0.05/0.10/0.15, and the
# mean SCD x 1e-2 (their SCD: a sum of squared distances), per CAD model and registration.
TABLE2 = {
    "chair": {
        ("GT annotation", "w/o sym"): (25.2, 82.2, 89.9, 21.6, 60.4, 78.7, 5.99),
        ("GT annotation", "w/ sym"): (34.4, 87.9, 94.0, 27.4, 68.5, 85.2, 5.43),
        ("top-1 retrieval", "w/o sym"): (15.4, 72.5, 86.4, 8.2, 35.7, 59.0, 7.53),
        ("top-1 retrieval", "w/ sym"): (23.2, 78.5, 88.9, 9.7, 40.5, 63.5, 6.81),
    },
    "table": {
        ("GT annotation", "w/o sym"): (19.2, 58.4, 72.5, 12.7, 38.5, 58.8, 7.20),
        ("GT annotation", "w/ sym"): (32.3, 69.4, 76.3, 26.1, 56.7, 70.1, 5.68),
        ("top-1 retrieval", "w/o sym"): (11.7, 40.9, 52.9, 4.8, 17.5, 28.5, 9.06),
        ("top-1 retrieval", "w/ sym"): (24.5, 50.2, 57.0, 10.7, 27.8, 41.2, 7.14),
    },
}

# Table III, ShapeNet retrieval: (Precision@M in %, top-1 Chamfer distance) per category.
TABLE3 = {
    "3D ResNet18": {"chair": (21.81, 0.182), "table": (17.49, 0.231)},
    "PointNet": {"chair": (25.65, 0.188), "table": (17.76, 0.234)},
    "FCGF": {"chair": (31.83, 0.132), "table": (36.19, 0.135)},
    "CORSAIR": {"chair": (51.47, 0.115), "table": (57.77, 0.112)},
}

# Sec. VI: timings of the paper's implementation.
TIMING = "features 0.2 s per object, retrieval 300 Hz, RANSAC registration slower than 1 Hz (GPU)"
