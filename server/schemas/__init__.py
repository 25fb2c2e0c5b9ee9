"""Request and response models of the REST API (the contract is docs/API.md).

``requests`` validates what a client sends; ``responses`` describes what the server returns;
``common`` holds the status words and helpers both use.
"""

from .common import *  # noqa: F403
from .common import __all__ as _common
from .requests import *  # noqa: F403
from .requests import __all__ as _requests
from .responses import *  # noqa: F403
from .responses import __all__ as _responses

__all__ = [*_common, *_requests, *_responses]
