"""Headless OpenGL contexts for the viewer.

The offscreen renderer needs nothing but a standalone OpenGL ≥ 3.3 core
context.  On a headless machine EGL (Mesa's llvmpipe when there is no GPU)
provides one without a display; where EGL is missing, moderngl's default
backend (GLX / WGL / CGL) is tried.
"""

from __future__ import annotations

import moderngl

from ..errors import BtfkitError

__all__ = ["create_context", "REQUIRED_GL_VERSION", "SYSTEM_PACKAGES"]

#: OpenGL version the shaders are written for (GLSL 330 core).
REQUIRED_GL_VERSION = 330

#: Debian packages that provide headless OpenGL (DESIGN.md, dependencies).
SYSTEM_PACKAGES = ("libegl1", "libgl1", "libegl-mesa0", "libgl1-mesa-dri")


def create_context() -> moderngl.Context:
    """A standalone moderngl context: EGL first, then the default backend.

    Raises :class:`btfkit.errors.BtfkitError` naming the system packages to
    install when neither backend yields an OpenGL 3.3 context.
    """
    failures = []
    for backend in ("egl", None):
        kwargs = {"backend": backend} if backend else {}
        try:
            return moderngl.create_standalone_context(require=REQUIRED_GL_VERSION, **kwargs)
        # glcontext reports a missing library or display as a bare Exception.
        except Exception as exc:  # noqa: BLE001
            failures.append(f"{backend or 'default'}: {str(exc).strip() or type(exc).__name__}")
    raise BtfkitError(
        f"no OpenGL {REQUIRED_GL_VERSION // 100}.{REQUIRED_GL_VERSION % 100 // 10} context "
        f"({'; '.join(failures)}); install the system packages {', '.join(SYSTEM_PACKAGES)}"
    )
