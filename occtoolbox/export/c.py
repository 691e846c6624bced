"""A controller as C99 for an embedded target: one header and one source file, no heap, and libm
(``floor`` and ``fmod``; ``cos``, ``sin``, ``hypot`` and ``atan2`` for an angle's linear lookup).

The table is the policy as flown, one small unsigned integer per grid state, and the control
values once per control; both lookups read it where :meth:`SegmentController.control` does (off
the target's faces, ``occ_read_state``). ``occ_control_nearest`` and
``occ_control_linear`` repeat :meth:`SegmentController.control`'s arithmetic operation for
operation (the periodic wrap ``lo + (x - lo) mod span`` before the division by the step, round
half to even for the nearest node, the clip at bounded edges, the corner weights multiplied in
axis order and summed in corner order), so that nearest lookups equal Python's bit for bit and
linear ones to rounding; tests/test_export_c.py compiles the files and holds them to that.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occtoolbox.core._io import SOFTWARE, check_output_folder, write_atomic
from occtoolbox.core.table_kernels import ANGLE_CANCELLED
from occtoolbox.definition.sets import face_band
from occtoolbox.errors import ArgumentError

#: The files an export writes into its folder.
HEADER, SOURCE = "occ_controller.h", "occ_controller.c"
#: The first line of both: how ``--force`` recognises them as occtoolbox's own.
MARK = f"/* {SOFTWARE}: generated controller table; edit the problem file, not this file. */"
#: Numbers per line in the generated tables.
PER_LINE = 16

_HEADER = """{mark}
/* {title}
 * Problem hash {problem_hash}; {states:,} states, {controls} controls of {components} component(s).
 *
 * x[d] is in internal units (angles in radians): x_internal = x_display * occ_axis_scale[d].
 * Axes: {axes}
 * Controls: {control_names}
 *
 * occ_control_nearest and occ_control_linear return 0 and write u[0 .. OCC_NU - 1], or return 1
 * and leave u unchanged where a component of x is NaN or infinite. Bounded axes are clipped to
 * the grid, periodic ones wrapped. occ_control is the lookup chosen at export: {lookup}.
 */
#ifndef OCC_CONTROLLER_H
#define OCC_CONTROLLER_H

#define OCC_NDIM {ndim}
#define OCC_NU {components}
#define OCC_NSTATES {states}L
#define OCC_NCONTROLS {controls}

extern const char *const occ_axis_names[OCC_NDIM];
extern const double occ_axis_scale[OCC_NDIM];

int occ_control_nearest(const double *x, double *u);
int occ_control_linear(const double *x, double *u);
int occ_control(const double *x, double *u);

#endif /* OCC_CONTROLLER_H */
"""

_SOURCE = """{mark}
/* The tables and lookups of {header}; C99, no heap, libm only. */
#include <math.h>
#include <stdint.h>
#include "{header}"

const char *const occ_axis_names[OCC_NDIM] = {{{names}}};
const double occ_axis_scale[OCC_NDIM] = {{{scales}}};

static const double occ_lo[OCC_NDIM] = {{{lo}}};
static const double occ_step[OCC_NDIM] = {{{step}}};
static const double occ_span[OCC_NDIM] = {{{span}}};
static const long occ_n[OCC_NDIM] = {{{n}}};
static const int occ_periodic[OCC_NDIM] = {{{periodic}}};
/* 1 for a control component that is an angle in radians, interpolated along the shorter arc */
static const int occ_angle[OCC_NU] = {{{angle}}};
static const double occ_pi = 3.141592653589793;

/* control values, OCC_NU per control */
static const double occ_values[OCC_NCONTROLS * OCC_NU] = {{
{values}
}};

/* the control index of every grid state, flat in C order (the last axis fastest) */
static const {index_type} occ_policy[OCC_NSTATES] = {{
{policy}
}};

/* a mod b for b > 0 as Python and numpy take it: the result has the sign of b */
static double occ_mod(double a, double b)
{{
    double m = fmod(a, b);
    if (m != 0.0 && m < 0.0) {{
        m += b;
    }}
    return m;
}}

/* an angle into [-pi, pi) */
static double occ_wrap(double a)
{{
    return occ_mod(a + occ_pi, 2.0 * occ_pi) - occ_pi;
}}

/* round half to even (numpy's rint), from floor alone */
static double occ_rint(double t)
{{
    double r = floor(t);
    double diff = t - r;
    if (diff > 0.5 || (diff == 0.5 && fmod(r, 2.0) != 0.0)) {{
        r += 1.0;
    }}
    return r;
}}

/* where the table is read for x (occtoolbox.core.table_kernels.off_faces): where the lookup
   (linear or not) would read a target node from outside the target, a coordinate between a face
   and the last node outside that face is moved onto that node */
static const double occ_band[8][OCC_NDIM] = {{
{band}
}};

static void occ_read_state(const double *x, double *y, int linear)
{{
    double off[OCC_NDIM];
    int d, near = 1;
    for (d = 0; d < OCC_NDIM; ++d) {{
        off[d] = x[d] - occ_band[0][d];
        if (occ_band[1][d] < HUGE_VAL) {{
            off[d] = occ_mod(off[d] + 0.5 * occ_band[1][d], occ_band[1][d]) - 0.5 * occ_band[1][d];
        }}
        y[d] = x[d];
        if (linear ? !(occ_band[2][d] < off[d] && off[d] < occ_band[7][d])
                   : !(occ_band[3][d] <= off[d] && off[d] <= occ_band[6][d])) {{
            near = 0;
        }}
    }}
    if (!near) {{
        return;
    }}
    for (d = 0; d < OCC_NDIM; ++d) {{
        if (occ_band[2][d] < off[d] && off[d] < occ_band[4][d]) {{
            y[d] = (x[d] - off[d]) + occ_band[2][d];
        }} else if (occ_band[5][d] < off[d] && off[d] < occ_band[7][d]) {{
            y[d] = (x[d] - off[d]) + occ_band[7][d];
        }}
    }}
}}

static int occ_finite(const double *x)
{{
    int d;
    for (d = 0; d < OCC_NDIM; ++d) {{
        if (!(x[d] - x[d] == 0.0)) {{ /* NaN and infinities give NaN */
            return 0;
        }}
    }}
    return 1;
}}

int occ_control_nearest(const double *x_in, double *u)
{{
    double x[OCC_NDIM];
    long flat = 0;
    int d, c;
    if (!occ_finite(x_in)) {{
        return 1;
    }}
    occ_read_state(x_in, x, 0);
    for (d = 0; d < OCC_NDIM; ++d) {{
        double xd = x[d];
        double t;
        long k;
        if (occ_periodic[d]) {{
            xd = occ_lo[d] + occ_mod(xd - occ_lo[d], occ_span[d]);
        }}
        t = occ_rint((xd - occ_lo[d]) / occ_step[d]);
        if (occ_periodic[d]) {{
            k = (long)occ_mod(t, (double)occ_n[d]);
        }} else {{
            k = t < 0.0 ? 0L : (t > (double)(occ_n[d] - 1) ? occ_n[d] - 1 : (long)t);
        }}
        flat = flat * occ_n[d] + k;
    }}
    for (c = 0; c < OCC_NU; ++c) {{
        u[c] = occ_values[(long)occ_policy[flat] * OCC_NU + c];
    }}
    return 0;
}}

int occ_control_linear(const double *x_in, double *u)
{{
    double x[OCC_NDIM];
    long lower[OCC_NDIM];
    double frac[OCC_NDIM];
    double cos_sum[OCC_NU], sin_sum[OCC_NU], heaviest[OCC_NU], most[OCC_NU];
    long corner;
    int d, c;
    if (!occ_finite(x_in)) {{
        return 1;
    }}
    occ_read_state(x_in, x, 1);
    for (d = 0; d < OCC_NDIM; ++d) {{
        double t;
        long k;
        if (occ_periodic[d]) {{
            t = (occ_lo[d] + occ_mod(x[d] - occ_lo[d], occ_span[d]) - occ_lo[d]) / occ_step[d];
            k = (long)floor(t);
        }} else {{
            t = (x[d] - occ_lo[d]) / occ_step[d];
            t = t < 0.0 ? 0.0 : (t > (double)(occ_n[d] - 1) ? (double)(occ_n[d] - 1) : t);
            k = (long)floor(t);
            if (k > occ_n[d] - 2) {{
                k = occ_n[d] - 2;
            }}
        }}
        lower[d] = k;
        frac[d] = t - (double)k;
    }}
    for (c = 0; c < OCC_NU; ++c) {{
        u[c] = 0.0;
        cos_sum[c] = 0.0;
        sin_sum[c] = 0.0;
        heaviest[c] = 0.0;
        most[c] = -1.0;
    }}
    for (corner = 0; corner < (1L << OCC_NDIM); ++corner) {{
        double w = 1.0;
        long flat = 0;
        for (d = 0; d < OCC_NDIM; ++d) {{
            long bit = (corner >> d) & 1L;
            long k = lower[d] + bit;
            if (occ_periodic[d]) {{
                k = k % occ_n[d];
            }}
            flat = flat * occ_n[d] + k;
            w = w * (bit ? frac[d] : 1.0 - frac[d]);
        }}
        for (c = 0; c < OCC_NU; ++c) {{
            double v = occ_values[(long)occ_policy[flat] * OCC_NU + c];
            if (occ_angle[c]) {{
                cos_sum[c] += w * cos(v);
                sin_sum[c] += w * sin(v);
                if (w > most[c]) {{
                    most[c] = w;
                    heaviest[c] = v;
                }}
            }} else {{
                u[c] += w * v;
            }}
        }}
    }}
    for (c = 0; c < OCC_NU; ++c) {{
        if (occ_angle[c]) {{
            /* the direction of the corners' weighted unit vectors; the heaviest corner's value
               where they cancel */
            u[c] = occ_wrap(hypot(cos_sum[c], sin_sum[c]) <= {cancelled} ? heaviest[c]
                            : atan2(sin_sum[c], cos_sum[c]));
        }}
    }}
    return 0;
}}

int occ_control(const double *x, double *u)
{{
    return occ_control_{lookup}(x, u);
}}
"""


def _numbers(values, fmt) -> str:
    items = [fmt(v) for v in values]
    return "\n".join("    " + ", ".join(items[i:i + PER_LINE]) + ","
                     for i in range(0, len(items), PER_LINE))


def _double(v: float) -> str:
    text = repr(float(v))  # the shortest text that reads back as the same double
    return text if any(ch in text for ch in ".en") else text + ".0"


def _band(controller) -> str:
    """The rows of ``occ_band``: the problem's :attr:`SegmentProblem.face_band` (without a problem,
    one that reads the table where the state is)."""
    problem = controller.problem
    band = problem.face_band if problem is not None else face_band(controller.grid, None)

    def number(v: float) -> str:
        return _double(v) if np.isfinite(v) else ("HUGE_VAL" if v > 0 else "-HUGE_VAL")

    return ",\n".join("    {" + ", ".join(number(v) for v in row) + "}" for row in band)


def _index_type(controls: int) -> tuple[str, int]:
    for name, size in (("uint8_t", 1), ("uint16_t", 2), ("uint32_t", 4)):
        if controls <= 1 << (8 * size):
            return name, size
    raise ArgumentError(f"{controls:,} controls do not fit a 32-bit index")  # pragma: no cover


def export_c(controller, path: str | Path, overwrite: bool = False,
             lookup: str | None = None) -> dict:
    """Write ``controller`` as ``occ_controller.h`` and ``occ_controller.c`` in the folder ``path``.

    Parameters
    ----------
    lookup : {"nearest", "linear"}
        What ``occ_control`` calls; both lookups are always in the file. Default: the
        controller's own (:attr:`~occtoolbox.solving.segment.SegmentController.lookup`).

    Returns
    -------
    dict
        ``file`` (the folder), ``files``, ``format``, ``variables``, and ``bytes``: the table as
        written (``index``, ``values``, ``total``) and ``total_float32``, with float control values.
    """
    lookup = controller.lookup if lookup is None else lookup
    if lookup not in ("nearest", "linear"):
        raise ArgumentError(f"lookup must be 'nearest' or 'linear', got {lookup!r}")
    graded = [a.name for a in controller.grid.axes if a.grade is not None]
    if graded:
        raise ArgumentError(f"the C export reads states through one scale per axis, and axes "
                            f"{graded} are graded (asinh); export --format npz or netcdf, whose "
                            "coordinates carry the graded nodes")
    folder = check_output_folder(path, (HEADER, SOURCE), overwrite)
    grid, controls = controller.grid, controller.controls
    values = np.asarray(controls.values, dtype=float)
    count, components = values.shape
    index_type, index_size = _index_type(count)
    axes = grid.axes
    fields = {
        "mark": MARK, "header": HEADER, "lookup": lookup, "ndim": grid.ndim,
        "components": components, "states": grid.size, "controls": count,
        "problem_hash": controller.problem_hash,
        "title": f"occtoolbox segment controller '{controller.description.get('name', 'segment')}'"
        .replace("*/", "* /"),
        "axes": "; ".join(f"{a.name} in [{a.lo:g}, {a.hi:g}]{' periodic' if a.periodic else ''}, "
                          f"{a.n} nodes, units {a.units or 'none'}" for a in axes).replace("*/", ""),
        "control_names": ", ".join(controls.names).replace("*/", ""),
        "names": ", ".join('"' + a.name.replace("\\", "\\\\").replace('"', '\\"') + '"'
                           for a in axes),
        "scales": ", ".join(_double(a.scale) for a in axes),
        "lo": ", ".join(_double(a.lo) for a in axes),
        "step": ", ".join(_double(a.step) for a in axes),
        "span": ", ".join(_double(a.hi - a.lo) for a in axes),
        "n": ", ".join(f"{a.n}L" for a in axes),
        "periodic": ", ".join("1" if a.periodic else "0" for a in axes),
        "angle": ", ".join("1" if angle else "0" for angle in controls.periodic),
        "values": _numbers(values.ravel(), _double),
        "index_type": index_type,
        "policy": _numbers(np.asarray(controller.policy_grid, dtype=np.int64), str),
        "cancelled": _double(ANGLE_CANCELLED),
        "band": _band(controller),
    }
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(folder / HEADER, _HEADER.format(**fields).encode(), overwrite=True)
    write_atomic(folder / SOURCE, _SOURCE.format(**fields).encode(), overwrite=True)
    sizes = {"index": grid.size * index_size, "values": values.size * 8}
    return {"file": str(folder), "files": [str(folder / HEADER), str(folder / SOURCE)],
            "format": "c", "lookup": lookup, "variables": ["policy", *controls.names],
            "bytes": {**sizes, "total": sum(sizes.values()),
                      "total_float32": sizes["index"] + values.size * 4}}
