"""RegistrationConfig: the options of register(), in a module that imports nothing heavy, so that
the command line can build its options (and answer --help) without importing torch."""

from __future__ import annotations

from dataclasses import dataclass, field

GENERATORS = ("keypoints", "features3d", "axes")  # pipeline._generator's names, "keypoints" the view-based one


@dataclass
class RegistrationConfig:
    retrieval: str = "sift"
    retrieval_options: dict = field(default_factory=dict)
    coarse: str = "keypoints"
    coarse_options: dict = field(default_factory=dict)
    top_k: int = 5
    n_views: int = 24  # viewpoints per model when it came without cameras
    match_width: int = 256  # render width for matching
    scale_stage: str = "check"  # "check": report only; "on": replace the coarse scale; "off"
    generators: tuple = ("keypoints", "features3d", "axes")  # Sim(3) hypothesis generators (GENERATORS)
    verify_width: int = 64  # render width of the verifier
    verify_views: int = 12  # viewpoints per hypothesis (half A's, half B's moved by it)
    refine: bool = True
    # coarse to fine; without the 128 level the demo's worst rotation at overlap 0.5 rose from 0.169 to
    # 0.230 deg over 10 seeds (benchmarks/results/demo_accuracy_full.md), so it stays
    refine_widths: tuple = (64, 128, 256)
    refine_iters: int = 10
    refine_views: int = 10
    depth_weight: float = 5.0  # weight of the relative-depth residual in refinement (0: colour only, as the paper)
    same_surface_tol: tuple = (0.03, 0.015, 0.01)  # per refinement level: compare pixels whose depths agree within this (0: all)
    # weight of the point-to-plane residuals between the models' centres in refinement, each block
    # standardised by its spread (refine.GeometryTerm; 0: renders only). 1 against 0 on wild.py's tune
    # split: demo median rotation 0.095 -> 0.065 deg, leica's unchanged (0.377 -> 0.371)
    geometry_weight: float = 1.0
    min_confidence: float = 0.5
    # below this confidence, also register B's mirror image: where it fits A as well as B, the evidence
    # cannot tell the object from its mirror image and registration fails (0: never)
    chirality_below: float = 0.9
    # larger models are estimated on their most visible Gaussians (0: all): a 2 x 1M pair estimated on
    # 150k each registered to 0.043 deg in 40 s (speed.md), the demo and 100k pairs are below it
    max_gaussians: int = 150_000
    backend: str = "auto"
    seed: int = 0
    progress: bool = False
