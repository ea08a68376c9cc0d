"""NMPC outer voltage loop (Section IV of the paper): formulation, backends, controller.

from pmsg_nmpc.control.nmpc import Nmpc, NmpcParams
nmpc = Nmpc(machine, bus, NmpcParams())          # backend "codegen" by default
i_d_ref, i_q_ref, stats = nmpc.step(v_dc, i_L, omega_r)  # every T_s; owns e_int
"""

from pmsg_nmpc.control.nmpc.backends import SolveOutcome, WarmStart, make_backend
from pmsg_nmpc.control.nmpc.codegen import CodegenError, cache_dir, find_compiler
from pmsg_nmpc.control.nmpc.controller import (
    Nmpc,
    NmpcBackendWarning,
    NmpcPlan,
)
from pmsg_nmpc.control.nmpc.formulation import BACKENDS, NmpcParams, NmpcProblem, build_problem

__all__ = [
    "BACKENDS",
    "CodegenError",
    "Nmpc",
    "NmpcBackendWarning",
    "NmpcParams",
    "NmpcPlan",
    "NmpcProblem",
    "SolveOutcome",
    "WarmStart",
    "build_problem",
    "cache_dir",
    "find_compiler",
    "make_backend",
]
