"""MultiConfig: the options of register_many(), importable without torch (the command line builds its
options from it)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MultiConfig:
    """Options of the many-model stages (the pairwise ones are RegistrationConfig's)."""

    min_view_matches: float = 16.0  # sift: verified matches of a model pair's best view pair to register it
    min_similarity: float = 0.6  # dinov2: cosine similarity of the best view pair to register it
    max_pairs_per_model: int | None = None  # register at most this many best-scoring pairs per model
    # with at most this many models every pair is registered, promising or not: retrieval finds nothing
    # where render keypoints fail (no cameras, low texture), and the other generators need no views
    try_all_pairs_up_to: int = 3
    optimize: bool = True  # global pose-graph optimisation (else the spanning tree's poses)
    sigmas: tuple = (1e-3, 2e-3, 1e-3)  # expected edge error: translation (of extent), rotation (rad), log-scale
    huber: float = 5.0  # Huber threshold on the whitened edge residual
    # an edge that still disagrees with the optimised poses by more than this is dropped (a wrong
    # registration that passed its own confidence test), worst first, and the graph solved again
    max_edge_rotation_deg: float = 3.0
    max_edge_scale: float = 0.03
    max_edge_translation: float = 0.03  # fraction of model 0's extent
    # photometric optimisation over the overlaps of all models (joint.py, benchmarks/results/multi_joint.md):
    # "photometric": every pair refitted at its own overlap views, the pose graph over those edges with
    # their photometric Hessians as information (a Laplace approximation of optimising all poses at once),
    # kept only when the refitted edges agree better around the loops; "gauss-seidel" (or True): sweeps
    # refining each model against its neighbours after the pose graph; "off" (or False): neither
    joint_refine: str | bool = "photometric"
    joint_sweeps: int = 1
