/* The vehicle guard's compiled one-vehicle choice (runtime/_vehicle_guard.c), registered by the runtime's
 * module (runtime/_step.c).
 */
#ifndef QNAV_RUNTIME_VEHICLE_GUARD_H
#define QNAV_RUNTIME_VEHICLE_GUARD_H

#include "../core/_native.h"

extern PyTypeObject VehicleGuardType;

#endif /* QNAV_RUNTIME_VEHICLE_GUARD_H */
