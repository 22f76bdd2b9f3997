// Lafortune lobes exactly as btfkit.reflectance.lafortune defines them
// (Lafortune et al., SIGGRAPH 1997; McAllister et al., Graphics Hardware 2002):
//
//   f_r = rho_d + rho_s * sum_j max(0, b_j)^n_j,
//   b_j = C_x wr_x wi_x + C_y wr_y wi_y + C_z wr_z wi_z,
//
// directions pointing away from the surface.  LAF_EXPONENT_MIN/MAX,
// LAF_BASE_MIN and LAF_MAX_LOBES are #defined from
// btfkit.reflectance.constants when the program is compiled.

// max(0, b)^n in the log domain, exp2(n log2 b): huge n cannot overflow an
// intermediate and tiny b underflows to zero.  b <= LAF_BASE_MIN is exactly
// zero so log2 never sees a negative, zero or denormal base; the negated
// comparison also sends a NaN base to zero.
float laf_lobe(vec4 lobe, vec3 wi, vec3 wr)
{
    float b = dot(lobe.xyz, wr * wi);
    if (!(b > LAF_BASE_MIN)) {
        return 0.0;
    }
    float n = clamp(lobe.w, LAF_EXPONENT_MIN, LAF_EXPONENT_MAX);
    return exp2(n * log2(b));
}

// f_r for one texel; the lobes sum in order j = 0, 1, ... as on the CPU.
vec3 laf_brdf(vec3 rho_d, vec3 rho_s, vec4 lobes[LAF_MAX_LOBES], int n_lobes,
              vec3 wi, vec3 wr)
{
    float lobe_sum = 0.0;
    for (int j = 0; j < LAF_MAX_LOBES; ++j) {
        if (j >= n_lobes) {
            break;
        }
        lobe_sum += laf_lobe(lobes[j], wi, wr);
    }
    return rho_d + rho_s * lobe_sum;
}

// The BTF value the cube stores: f_r * max(0, cos theta_i) when the cosine is
// included (DESIGN.md, "BTF value"), else f_r.
vec3 laf_btf(vec3 f_r, vec3 wi, bool cos_included)
{
    return cos_included ? f_r * max(wi.z, 0.0) : f_r;
}
