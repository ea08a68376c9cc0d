/* The current a load of plant/loads.py draws at bus voltage v (A), the operations of its
 * Python `current`: kind 0 resistive (value = R), 1 constant current (value = I),
 * 2 constant power (value = P, knee = v_knee: resistive below it). Included by the
 * simulation kernels (kernels.c) and the grid's network step (grid/network.c). */
#ifndef PMSG_LOAD_CURRENT_H
#define PMSG_LOAD_CURRENT_H
#include <math.h>

static double load_current(int kind, double value, double knee, double v) {
    if (kind == 0) return v / value;
    if (kind == 1) return value;
    if (v >= knee) return value / v;
    return value * v / pow(knee, 2.0);
}

#endif
