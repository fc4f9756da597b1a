"""The numeric core of guided policy search: NumPy and SciPy.

The LQR's two recursions over time also run compiled by Numba when it is
installed (:mod:`~memgps.core.compiled`: the same BLAS and LAPACK calls, bit
for bit the NumPy loops, which are the fallback and run with ``MEMGPS_NUMBA=0``).

Modules, in the order the algorithm uses them:

* :mod:`~memgps.core.lingauss` -- linear-Gaussian controllers and exploration noise;
* :mod:`~memgps.core.initialization` -- initial controllers (LQR on a guessed model, PD);
* :mod:`~memgps.core.costs` -- costs with analytic derivatives and their quadratic model;
* :mod:`~memgps.core.gmm` -- Gaussian mixtures by EM;
* :mod:`~memgps.core.dynamics` -- linear-Gaussian dynamics by regression with a GMM prior;
* :mod:`~memgps.core.lqr` -- KL-constrained LQR, the dual search on eta, step sizes;
* :mod:`~memgps.core.memory` -- memory-state augmentation.

Importing this package never imports torch or mujoco (nor Numba, which loads
on the first compiled call).
"""

from memgps.core.costs import (
    ActionCost,
    Cost,
    CostExpansion,
    CostSum,
    Penalty,
    PointCost,
    QuadraticCost,
    Ramp,
    StateCost,
    quadratize,
)
from memgps.core.dynamics import (
    DynamicsPriorGMM,
    GMMPrior,
    LinearGaussianDynamics,
    NIWPrior,
    fit_dynamics,
)
from memgps.core.gmm import GaussianMixture, fit_gmm
from memgps.core.initialization import constant_controller, init_lqr, init_pd, lqr_gains
from memgps.core.lingauss import LinearGaussianController, sample_noise
from memgps.core.lqr import (
    Marginals,
    PolicyTerm,
    QuadraticTerm,
    SolveStatus,
    TrajOptReport,
    adapt_step_multiplier,
    backward_pass,
    controller_kl,
    expected_cost,
    forward_pass,
    kl_penalty_term,
    solve_kl_constrained,
)
from memgps.core.memory import MemoryLayout, augment_cost, augment_dynamics, pad_controller

__all__ = [name for name in dir() if not name.startswith("_")]
