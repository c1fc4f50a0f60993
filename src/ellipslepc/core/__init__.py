"""The model (layer 1): contact geometry and its exact derivatives, neighbour lists, the packing
data model (with random configurations and tilings), and the paper's contact counting.

Nothing here knows about files, matrices or solvers.
"""
from .contacts import ContactStats, contact_stats, rattlers
from .geometry import (GB, MODELS, PW, dof_per_particle, model_code, pair_contact,
                       particle_frames, rotate_orientation, tangent_basis)
from .neighbours import VerletList, adjacency, candidate_pairs, minimum_image
from .packing import Packing, default_inertia, packing_fraction, random_packing, tile_packing

__all__ = ["ContactStats", "contact_stats", "rattlers", "GB", "MODELS", "PW",
           "dof_per_particle", "model_code", "pair_contact", "particle_frames",
           "rotate_orientation", "tangent_basis", "VerletList", "adjacency", "candidate_pairs",
           "minimum_image", "Packing", "default_inertia", "packing_fraction", "random_packing",
           "tile_packing"]
