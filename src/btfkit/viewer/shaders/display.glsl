// The display transform of btfkit.viewer.tonemap.display_encode, for the
// window (display.frag) and the web page: exposure-scaled linear RGB, the
// ACES filmic curve (Narkowicz's fit) or none, sRGB-encoded (IEC
// 61966-2-1); with `knee` > 0 the logarithmic shoulder above it,
// D = D(knee) + slope * ln(x / knee) (tonemap.shoulder).

vec3 display_filmic(vec3 x)
{
    x = max(x, vec3(0.0));
    return clamp((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0);
}

vec3 display_srgb(vec3 x)
{
    x = clamp(x, 0.0, 1.0);
    return mix(12.92 * x, 1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, vec3(greaterThan(x, vec3(0.0031308))));
}

// tonemap 1: filmic (knee, slope: tonemap.shoulder; knee 0: none), 0: none (linear, clipped)
vec3 display_transform(vec3 scaled, int tonemap, float knee, float slope)
{
    if (tonemap != 1) {
        return display_srgb(scaled);
    }
    vec3 d = display_srgb(display_filmic(scaled));
    if (knee > 0.0) {
        vec3 bent = display_srgb(display_filmic(vec3(knee))) + slope * log(max(scaled, vec3(knee)) / knee);
        d = mix(d, clamp(bent, 0.0, 1.0), vec3(greaterThan(scaled, vec3(knee))));
    }
    return d;
}
