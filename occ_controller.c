/* occtoolbox 0.1.0: generated controller table; edit the problem file, not this file. */
/* The tables and lookups of occ_controller.h; C99, no heap, libm's floor and fmod only. */
#include <math.h>
#include <stdint.h>
#include "occ_controller.h"

const char *const occ_axis_names[OCC_NDIM] = {"x", "th"};
const double occ_axis_scale[OCC_NDIM] = {1.0, 0.017453292519943295};

static const double occ_lo[OCC_NDIM] = {0.0, -3.141592653589793};
static const double occ_step[OCC_NDIM] = {0.2, 1.5707963267948966};
static const double occ_span[OCC_NDIM] = {2.0, 6.283185307179586};
static const long occ_n[OCC_NDIM] = {11L, 4L};
static const int occ_periodic[OCC_NDIM] = {0, 1};
/* 1 for a control component that is an angle in radians, interpolated along the shorter arc */
static const int occ_angle[OCC_NU] = {0};
static const double occ_pi = 3.141592653589793;

/* control values, OCC_NU per control */
static const double occ_values[OCC_NCONTROLS * OCC_NU] = {
    -0.5, 0.0, 0.5,
};

/* the control index of every grid state, flat in C order (the last axis fastest) */
static const uint8_t occ_policy[OCC_NSTATES] = {
    2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2,
    2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2,
    2, 2, 2, 2, 2, 2, 2, 2, 0, 0, 0, 0,
};

/* a mod b for b > 0 as Python and numpy take it: the result has the sign of b */
static double occ_mod(double a, double b)
{
    double m = fmod(a, b);
    if (m != 0.0 && m < 0.0) {
        m += b;
    }
    return m;
}

/* an angle into [-pi, pi) */
static double occ_wrap(double a)
{
    return occ_mod(a + occ_pi, 2.0 * occ_pi) - occ_pi;
}

/* round half to even (numpy's rint), from floor alone */
static double occ_rint(double t)
{
    double r = floor(t);
    double diff = t - r;
    if (diff > 0.5 || (diff == 0.5 && fmod(r, 2.0) != 0.0)) {
        r += 1.0;
    }
    return r;
}

static int occ_finite(const double *x)
{
    int d;
    for (d = 0; d < OCC_NDIM; ++d) {
        if (!(x[d] - x[d] == 0.0)) { /* NaN and infinities give NaN */
            return 0;
        }
    }
    return 1;
}

int occ_control_nearest(const double *x, double *u)
{
    long flat = 0;
    int d, c;
    if (!occ_finite(x)) {
        return 1;
    }
    for (d = 0; d < OCC_NDIM; ++d) {
        double xd = x[d];
        double t;
        long k;
        if (occ_periodic[d]) {
            xd = occ_lo[d] + occ_mod(xd - occ_lo[d], occ_span[d]);
        }
        t = occ_rint((xd - occ_lo[d]) / occ_step[d]);
        if (occ_periodic[d]) {
            k = (long)occ_mod(t, (double)occ_n[d]);
        } else {
            k = t < 0.0 ? 0L : (t > (double)(occ_n[d] - 1) ? occ_n[d] - 1 : (long)t);
        }
        flat = flat * occ_n[d] + k;
    }
    for (c = 0; c < OCC_NU; ++c) {
        u[c] = occ_values[(long)occ_policy[flat] * OCC_NU + c];
    }
    return 0;
}

int occ_control_linear(const double *x, double *u)
{
    long lower[OCC_NDIM];
    double frac[OCC_NDIM];
    double first[OCC_NU];
    long corner;
    int d, c;
    if (!occ_finite(x)) {
        return 1;
    }
    for (d = 0; d < OCC_NDIM; ++d) {
        double t;
        long k;
        if (occ_periodic[d]) {
            t = (occ_lo[d] + occ_mod(x[d] - occ_lo[d], occ_span[d]) - occ_lo[d]) / occ_step[d];
            k = (long)floor(t);
        } else {
            t = (x[d] - occ_lo[d]) / occ_step[d];
            t = t < 0.0 ? 0.0 : (t > (double)(occ_n[d] - 1) ? (double)(occ_n[d] - 1) : t);
            k = (long)floor(t);
            if (k > occ_n[d] - 2) {
                k = occ_n[d] - 2;
            }
        }
        lower[d] = k;
        frac[d] = t - (double)k;
    }
    for (c = 0; c < OCC_NU; ++c) {
        u[c] = 0.0;
        first[c] = 0.0; /* set at corner 0, before it is read */
    }
    for (corner = 0; corner < (1L << OCC_NDIM); ++corner) {
        double w = 1.0;
        long flat = 0;
        for (d = 0; d < OCC_NDIM; ++d) {
            long bit = (corner >> d) & 1L;
            long k = lower[d] + bit;
            if (occ_periodic[d]) {
                k = k % occ_n[d];
            }
            flat = flat * occ_n[d] + k;
            w = w * (bit ? frac[d] : 1.0 - frac[d]);
        }
        for (c = 0; c < OCC_NU; ++c) {
            double v = occ_values[(long)occ_policy[flat] * OCC_NU + c];
            if (corner == 0) {
                first[c] = v;
            }
            u[c] += w * (occ_angle[c] ? occ_wrap(v - first[c]) : v);
        }
    }
    for (c = 0; c < OCC_NU; ++c) {
        if (occ_angle[c]) {
            u[c] = occ_wrap(first[c] + u[c]);
        }
    }
    return 0;
}

int occ_control(const double *x, double *u)
{
    return occ_control_nearest(x, u);
}
