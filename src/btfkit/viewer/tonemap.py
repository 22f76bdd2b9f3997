"""From scene-referred renders to pictures people look at: the preview
transform (automatic exposure at the photographic key, the filmic curve and
its logarithmic shoulder), defined in :mod:`btfkit.store.tonemap` so that
every picture of linear values, the thumbnail sheets of ``btfkit info``
included, goes through the one curve; the viewer's names for it."""

from __future__ import annotations

from ..store.tonemap import *  # noqa: F401,F403 (the viewer's names for the one implementation)
from ..store.tonemap import __all__  # noqa: F401
