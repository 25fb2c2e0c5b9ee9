"""Estimators of k and c with propagated uncertainties, one topic a module.

- :mod:`.static` (block B of the paper): k from the mean grip angles by Eq. 18, and the same
  balance for a grip that still creeps;
- :mod:`.direct`: the direct estimator of k and c from theta4/theta2 and jaw 4's force
  balance (Eq. 38, affine in k and c);
- :mod:`.joint`: c at known k from several frequencies at once, on the amplitudes |W21| (the
  paper's blocks C-E, jointly) or on the phases;
- :mod:`.misfit`: when a fit's misfit widens its covariance (a p-value, never with dof <= 2);
- :mod:`.model_error`: an O(eps^2) estimate of the linearization's error on theta4/theta2
  (the quasi-static describing function over the measured orbit).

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
