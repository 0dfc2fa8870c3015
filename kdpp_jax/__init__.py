"""kdpp-jax: Kernel Dynamic Policy Programming (Cui, Matsubara, Sugimoto, Humanoids 2016) in JAX.

Each piece of Algorithm 1 is a small pure function you can import, jit and test alone:

* :mod:`kdpp_jax.kernels`: the Gaussian product kernel and its Gram matrices;
* :mod:`kdpp_jax.preferences`: all-action preferences Psi(s, .) by the factored product form;
* :mod:`kdpp_jax.dpp`: the Boltzmann soft-max operator (Eq. 7) and the DPP target (Eq. 9);
* :mod:`kdpp_jax.dictionary`: the padded ALD dictionary (Eqs. 15-19, Algorithm 1 lines 7-15);
* :mod:`kdpp_jax.regression`: the sparse (subset-of-regressors) solve for the dual weights;
* :mod:`kdpp_jax.learner`: the jitted iteration of Algorithm 1.

The learner talks to environments only through a small protocol and never imports ``envs``.
"""

from kdpp_jax.dictionary import Dictionary, ald_novelty, empty_dictionary, grow_dictionary
from kdpp_jax.dpp import boltzmann_softmax, dpp_target
from kdpp_jax.kernels import KernelParams, product_gram, rbf_gram
from kdpp_jax.learner import Learner, LearnerConfig, LearnerState, make_learner
from kdpp_jax.preferences import action_preferences, action_preferences_direct
from kdpp_jax.regression import subset_of_regressors_solve

__version__ = "0.1.0"

__all__ = [
    "Dictionary",
    "KernelParams",
    "Learner",
    "LearnerConfig",
    "LearnerState",
    "action_preferences",
    "action_preferences_direct",
    "ald_novelty",
    "boltzmann_softmax",
    "dpp_target",
    "empty_dictionary",
    "grow_dictionary",
    "make_learner",
    "product_gram",
    "rbf_gram",
    "subset_of_regressors_solve",
]
