"""Batched physics validation: a pool of CPU MuJoCo processes vs MJX (``mjx.step``, vmapped).

    python -m benchmarks.physics_batch [--grasps 32] [--processes N] [--mjx-batch 64]
        [--mjx-steps 50] [--skip-mjx] [--skip-cpu] [--json FILE]

Measures (1) serial CPU MuJoCo hold tests per second, (2) the same on a process pool
started for the call and (3) on one kept across calls (``physics.validation_pool``), (4) MJX:
compile time and the time of ``--mjx-steps`` vmapped ``mjx.step`` calls for a batch of models
with the same settings, projected to the hold test's steps per grasp (:func:`protocol_steps`:
the two squeeze ramps and the six pushes of ``physics.ValidationConfig``). MJX physics is only
timed, not used for verdicts.

Results: ``benchmarks/results/physics-batch_<device>.json`` (``<device>`` JAX's default device,
which runs MJX; ``--json`` elsewhere), overwritten by the next run.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from benchmarks import common

BOX = dict(size=[1.0, 2.0, 1.0], position=[0.0, 0.0, 2.6])


def pinch(pen=0.0, z=2.6, box_x=1.0, l1=2.0, l2=1.414, rt=0.375):
    """The Salisbury pinch of tests/test_physics.py (fingers on -x face, thumb on +x)."""

    def ik(u, v):
        t2 = np.arccos(np.clip((u * u + v * v - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1, 1))
        return np.arctan2(u, v) - np.arctan2(l2 * np.sin(t2), l1 + l2 * np.cos(t2)), t2

    tx = box_x / 2 + rt - pen
    q = np.zeros((3, 3))
    q[0, 1:] = q[1, 1:] = ik(1.0 - tx, z)
    q[2, 1:] = ik(1.0 - tx, z)
    return q


def protocol_steps(P) -> int:
    """Simulation steps of one hold test with ``P.ValidationConfig()`` (``P`` the
    ``jaxgrasp.physics`` module): pregrasp -> grasp -> squeeze ramps, then each push."""
    cfg = P.ValidationConfig()
    ramps = 2 * cfg.squeeze_waypoints * cfg.squeeze_substeps
    return ramps + len(P.DIRECTIONS) * int(round(cfg.force_duration / cfg.timestep))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.physics_batch",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--grasps", type=int, default=32)
    ap.add_argument("--processes", type=int, default=os.cpu_count())
    ap.add_argument("--mjx-batch", type=int, default=64)
    ap.add_argument("--mjx-steps", type=int, default=50)
    ap.add_argument("--skip-mjx", action="store_true")
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--json", metavar="FILE",
                    help="default: benchmarks/results/physics-batch_<device>.json")
    args = ap.parse_args(argv)

    from jaxgrasp import physics as P
    from jaxgrasp.hands import salisbury_hand
    from jaxgrasp.objects import Box

    hand, box = salisbury_hand(), Box(**BOX)
    rng = np.random.default_rng(0)
    grasps = [(hand, box, pinch(pen=0.02) + rng.normal(0, 0.03, (3, 3)))
              for _ in range(args.grasps)]
    steps = 10 * 10 + 6 * 500
    result = {"settings": {k: v for k, v in vars(args).items() if k != "json"},
              "mujoco_steps_per_grasp": steps}
    print(f"cpus={os.cpu_count()}  mujoco steps/grasp={steps}")

    if not args.skip_cpu:
        t = time.perf_counter()
        serial = P.validate_many(grasps, processes=1)
        ts = time.perf_counter() - t
        held = sum(r.success for r in serial)
        print(f"serial CPU MuJoCo: {len(grasps) / ts:.1f} grasps/s ({ts / len(grasps) * 1e3:.1f} "
              f"ms/grasp); held {held}/{len(grasps)}")
        t = time.perf_counter()
        pooled = P.validate_many(grasps, processes=args.processes)
        tp = time.perf_counter() - t
        print(f"pool x{args.processes} (incl. spawn): {len(grasps) / tp:.1f} grasps/s")
        assert [r.success for r in pooled] == [r.success for r in serial]
        with P.validation_pool(args.processes) as pool:  # kept across calls, as a long run does
            t = time.perf_counter()
            P.validate_many(grasps[:1], pool=pool)
            t_start = time.perf_counter() - t
            t = time.perf_counter()
            kept = P.validate_many(grasps, pool=pool)
            tk = time.perf_counter() - t
        print(f"kept pool x{args.processes}: {len(grasps) / tk:.1f} grasps/s (first call, one "
              f"grasp, {t_start:.2f} s: the workers' start)")
        assert [r.success for r in kept] == [r.success for r in serial]
        result["cpu"] = {"grasps": len(grasps), "held": held, "serial_s": ts,
                         "serial_grasps_per_s": len(grasps) / ts, "pool_processes": args.processes,
                         "pool_s": tp, "pool_grasps_per_s": len(grasps) / tp,
                         "kept_pool_start_s": t_start, "kept_pool_s": tk,
                         "kept_pool_grasps_per_s": len(grasps) / tk}

    if not args.skip_mjx:
        result["mjx"] = _mjx(P, hand, box, grasps, args.mjx_batch, args.mjx_steps)
    return common.finish(result, args.json or common.result_path("physics-batch"))


def _mjx(P, hand, box, grasps, batch: int, steps: int) -> dict:
    """Compile time and time per batched ``mjx.step`` of ``batch`` copies of the grasps' models."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    q = grasps[0][2]
    model = mujoco.MjModel.from_xml_string(P.hand_mjcf(hand, box, q=q))
    # qpos addresses by the names hand_mjcf gives: joints f{i}_j{j}, the body "object"
    f, j = np.shape(q)
    hand_qadr = np.array([[model.joint(f"f{a}_j{b}").qposadr[0] for b in range(j)]
                          for a in range(f)])
    obj_qadr = int(model.jnt_qposadr[model.body(P.OBJECT_BODY).jntadr[0]])
    mx = mjx.put_model(model, impl="jax")
    d0 = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d0, 0)
    dx = mjx.put_data(model, d0, impl="jax")
    qs = jnp.asarray(np.stack([g[2] for g in grasps] * (batch // len(grasps) + 1))[:batch])
    qadr = jnp.asarray(hand_qadr.ravel())

    def init(qi):
        return dx.replace(qpos=dx.qpos.at[qadr].set(qi.ravel()), ctrl=qi.ravel())

    def rollout(d):
        def body(d, _):
            return mjx.step(mx, d), None
        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d

    f = jax.jit(jax.vmap(lambda qi: rollout(init(qi))))
    t = time.perf_counter()
    out = f(qs)
    jax.block_until_ready(out.qpos)
    tc = time.perf_counter() - t
    t = time.perf_counter()
    out = f(qs)
    jax.block_until_ready(out.qpos)
    tr = time.perf_counter() - t
    per_step = tr / steps
    total = protocol_steps(P)
    proj = per_step * total / batch
    z = float(out.qpos[0, obj_qadr + 2])
    print(f"MJX ({jax.default_backend()}) batch {batch}: compile {tc:.1f} s, {per_step * 1e3:.2f} "
          f"ms per batched step -> {1 / proj:.1f} grasps/s projected for {total} steps")
    print("MJX final object z (m, sanity):", z)
    return {"backend": jax.default_backend(), "batch": batch, "steps": steps,
            "compile_and_first_run_s": tc, "run_s": tr, "per_batched_step_s": per_step,
            "projected_grasps_per_s": 1 / proj, "final_object_z_m": z}


if __name__ == "__main__":
    main()
