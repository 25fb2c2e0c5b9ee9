"""Estimators of k and c with propagated uncertainties, one topic a module.

``static`` (block B), ``direct`` (the direct fit), ``joint`` (c from amplitudes or phases).

- :func:`static_stiffness` (block B of the paper): k from the mean grip angles by Eq. 18,
  its std propagated from the angles' covariance through a numerical gradient.
- :func:`creep_corrected_stiffness`: the same balance for a grip that still creeps (a slow
  sample: c / k of tens of seconds), with the measured angular rates and a known c.
- :func:`direct_estimate`: the direct estimator. The second linearized equation (Eq. 38)

  .. math:: (b_{41} s + b_{40}) + (a_{42} s^2 + a_{41} s + a_{40})\\,H(s) = 0

  is affine in (k, c) (the coefficients of Eqs. 37-38 are), so with the measured
  H = delta theta4 / delta theta2 at s = i omega it reads k g_k + c g_c = r, two real
  equations per frequency. Several frequencies give a weighted least squares whose weights
  come from the covariance of H mapped through dq/dH = p4(i omega) (errors in variables to
  first order, "effective variance"), iterated because p4 depends on (k, c). The same
  equation at zero frequency, jaw 4's force balance averaged over a block (:class:`Balance`,
  exact for the nonlinear plant), adds one row per block and carries most of the
  information on k. A misfit
  larger than noise explains widens the covariance (:func:`mismatch_scale`).
- :func:`linearisation_error`: an O(eps^2) estimate of the linearization's error on
  theta4/theta2 (the quasi-static describing function over the measured orbit).
- :func:`joint_damping`: c at known k from several frequencies at once, by least squares on
  the amplitudes |W21| (the paper's blocks C-E, jointly) or on the phases.

All functions are pure; k in N/m, c in N s/m, omega in rad/s.
"""

from .direct import *  # noqa: F403
from .direct import __all__ as _direct
from .joint import *  # noqa: F403
from .joint import __all__ as _joint
from .misfit import *  # noqa: F403
from .misfit import __all__ as _misfit
from .model_error import *  # noqa: F403
from .model_error import __all__ as _model_error
from .static import *  # noqa: F403
from .static import __all__ as _static

__all__ = [*_static, *_direct, *_joint, *_misfit, *_model_error]
