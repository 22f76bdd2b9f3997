"""Constants and clamping rules of the reflectance model.

These are the single source of truth: the GLSL shaders receive them as
``#define`` lines generated from this module (see ``glsl_defines``).
"""

#: Smallest and largest lobe exponent n.  Below 0.5 a lobe is flatter than a
#: cosine and indistinguishable from the diffuse term; above 1e4 the lobe is
#: narrower (≈ 1/√n rad ≈ 0.6°) than any dome samples and its peak is set by
#: float precision of C rather than by data.
EXPONENT_MIN = 0.5
EXPONENT_MAX = 1.0e4

#: A lobe base (ω_r·diag(C)·ω_i) at or below this contributes zero.  It is
#: the smallest normal float32, so log(base) is finite in float32 and GLSL.
BASE_MIN = 1.1754944e-38

#: Most lobes a texel may have.
MAX_LOBES = 3


def glsl_defines() -> str:
    """``#define`` lines for the shaders, from the constants above."""
    return "\n".join(
        [
            f"#define LAF_EXPONENT_MIN {EXPONENT_MIN:.9e}",
            f"#define LAF_EXPONENT_MAX {EXPONENT_MAX:.9e}",
            f"#define LAF_BASE_MIN {BASE_MIN:.9e}",
            f"#define LAF_MAX_LOBES {MAX_LOBES}",
        ]
    )
