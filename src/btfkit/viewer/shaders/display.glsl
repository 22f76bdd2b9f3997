// The display transform of btfkit.viewer.tonemap and render.save_png, for
// the window (display.frag) and the web page: exposure-scaled linear RGB,
// optionally the ACES filmic curve (Narkowicz's fit), then clipped and
// sRGB-encoded (IEC 61966-2-1).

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

// tonemap 1: filmic, 0: none (linear, clipped)
vec3 display_transform(vec3 scaled, int tonemap)
{
    return display_srgb(tonemap == 1 ? display_filmic(scaled) : scaled);
}
