/* occtoolbox 0.1.0: generated controller table; edit the problem file, not this file. */
/* occtoolbox segment controller 'b'
 * Problem hash 5444f91673432dd05736b6c20bb0b8de1d2b27536f2eafa6f0a50be7cb629739; 44 states, 3 controls of 1 component(s).
 *
 * x[d] is in internal units (angles in radians): x_internal = x_display * occ_axis_scale[d].
 * Axes: x in [0, 2], 11 nodes, units none; th in [-3.14159, 3.14159] periodic, 4 nodes, units deg
 * Controls: u
 *
 * occ_control_nearest and occ_control_linear return 0 and write u[0 .. OCC_NU - 1], or return 1
 * and leave u unchanged where a component of x is NaN or infinite. Bounded axes are clipped to
 * the grid, periodic ones wrapped. occ_control is the lookup chosen at export: nearest.
 */
#ifndef OCC_CONTROLLER_H
#define OCC_CONTROLLER_H

#define OCC_NDIM 2
#define OCC_NU 1
#define OCC_NSTATES 44L
#define OCC_NCONTROLS 3

extern const char *const occ_axis_names[OCC_NDIM];
extern const double occ_axis_scale[OCC_NDIM];

int occ_control_nearest(const double *x, double *u);
int occ_control_linear(const double *x, double *u);
int occ_control(const double *x, double *u);

#endif /* OCC_CONTROLLER_H */
