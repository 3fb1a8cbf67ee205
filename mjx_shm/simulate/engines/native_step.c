/* Settling and shaking loops of the native CPU backend (mjx_shm/simulate/engines/native.py).
 *
 * The physics step `shm_step` and the kinematics `shm_pose` are generated from the fused
 * scalar program (mjx_shm/simulate/physics/codegen.py) and precede this file in one translation
 * unit, with SHM_NQ, SHM_NV, SHM_NP (contact pairs), SHM_NPOSE (pose outputs: xpos and xmat
 * of each response body) and SHM_DT defined. The loops follow MuJoCo C backend's
 * (mujoco_c.CSimulator) settle and simulate, step for step.
 */
#include <string.h>

/* Settles from (q, v, z) in place: chunks of `chunk` steps until every |qvel| < tol after a
 * chunk, at most n_chunks. Returns the time taken (s). */
double shm_settle(double *q, double *v, double *z, const double *stiff, const double *damp,
                  const double *k, const double *c, int n_chunks, int chunk, double tol) {
  double qn[SHM_NQ], vn[SHM_NV], zn[3 * SHM_NP], pose[SHM_NPOSE], pelvis[3];
  const double zero[3] = {0.0, 0.0, 0.0};
  double t = 0.0;
  for (int i = 0; i < n_chunks; ++i) {
    for (int j = 0; j < chunk; ++j) {
      shm_step(q, v, z, stiff, damp, k, c, zero, zero, qn, vn, zn, pose, pelvis);
      memcpy(q, qn, sizeof qn);
      memcpy(v, vn, sizeof vn);
      memcpy(z, zn, sizeof zn);
    }
    t += chunk * SHM_DT;
    int rest = 1;
    for (int d = 0; d < SHM_NV; ++d)
      if (!(fabs(v[d]) < tol)) rest = 0;      /* NaN is not at rest */
    if (rest) break;
  }
  return t;
}

/* Shakes from the settled (q, v, z) in place. disp, vel: (n_samples * substeps, 3) platform
 * displacement and velocity per step. pose_out: (n_samples, SHM_NPOSE) pose at each
 * sample's last step. Returns n_samples, or -(i + 1) if sample i diverged (a non-finite
 * state, or the pelvis more than max_excursion from pelvis0). */
int shm_excite(double *q, double *v, double *z, const double *stiff, const double *damp,
               const double *k, const double *c, int n_samples, int substeps,
               const double *disp, const double *vel, const double *pelvis0,
               double max_excursion, double *pose_out) {
  double qn[SHM_NQ], vn[SHM_NV], zn[3 * SHM_NP], pose[SHM_NPOSE], pelvis[3];
  for (int i = 0; i < n_samples; ++i) {
    for (int j = 0; j < substeps; ++j) {
      const long s = (long)i * substeps + j;
      shm_step(q, v, z, stiff, damp, k, c, disp + 3 * s, vel + 3 * s, qn, vn, zn, pose,
               pelvis);
      memcpy(q, qn, sizeof qn);
      memcpy(v, vn, sizeof vn);
      memcpy(z, zn, sizeof zn);
    }
    int finite = 1;
    for (int d = 0; d < SHM_NQ; ++d)
      if (!isfinite(q[d])) finite = 0;
    const double dx = pelvis[0] - pelvis0[0], dy = pelvis[1] - pelvis0[1],
                 dz = pelvis[2] - pelvis0[2];
    if (!finite || sqrt(dx * dx + dy * dy + dz * dz) > max_excursion) return -(i + 1);
    memcpy(pose_out + (long)i * SHM_NPOSE, pose, sizeof pose);
  }
  return n_samples;
}
