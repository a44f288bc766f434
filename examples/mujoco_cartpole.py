#!/usr/bin/env python3
"""A real physics plant for stabilizer: Gymnasium's MuJoCo cart-pole
(`InvertedPendulum-v5`), simulated by the MuJoCo physics engine, as an
external plant on the `stabilizer_plant` package.

    pip install ./python "gymnasium[mujoco]"
    python examples/mujoco_cartpole.py --loop pole            # one terminal
    stabilizer run --plant external --loop pole --rate-hz 100 # another

The state is the environment's observation, [cart position (m), pole
angle (rad), cart velocity (m/s), pole angular velocity (rad/s)], less
the upright equilibrium: the learner fits x(t+1) = A x(t) + B u(t) around
x = 0, so a plant publishes its deviation from the equilibrium (and drops
constant entries). This model's pole is not quite straight (its capsule
runs from (0, 0, 0) to (0.001, 0, 0.6)), so it balances at an angle of
-atan(0.0005 / 0.3) = -1.67 mrad, not at 0; read from the model, that
angle is subtracted here. Published raw, the learned gain holds the pole
where u = 0 balances that offset, which parks the cart anywhere from a few
centimetres to tens of centimetres off centre. The input is the
cart force, clipped by the environment to [-3, 3]. One `env.step` (0.04 s
of simulated time) per tick; every step a small random force pushes the
cart and the pole (`--force-std`), the plant's own noise.

The plant announces its limits to the service (|cart| <= 1 m, |angle| <=
0.2 rad, |force| <= 3 N; `--no-limits` keeps them to itself), so no
configuration is needed: exploration stays inside them and the controller
saturates at the force limit.

The environment terminates when |angle| > 0.2 rad: the plant then raises
`Terminated` (reason code 2: state coordinate 1, the angle, crossed its
limit), the run ends and the service reports `plant_terminated`, never
stabilized. `--fall` turns that off and lets the pole fall on its own
stop: a plant that lies about nothing, for testing that the service's
verdict does not either.

At the end it prints one JSON line (and writes `--report`): the run
summary plus `max_abs_angle`, `pole_up` (|angle| stayed below 0.2 rad) and
`steps_upright`.
"""

import argparse
import json
import math
import os

import gymnasium as gym
import numpy as np
from stabilizer_plant import Terminated, run

ANGLE_LIMIT = 0.2  # rad: the environment's own termination

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--loop", default="default", help="loop name (namespace of the services)")
ap.add_argument("--domain", default=None, help="iceoryx2 domain of the service's --domain")
ap.add_argument("--rate-hz", type=float, default=100.0)
ap.add_argument("--seed", type=int, default=0, help="seeds the environment's reset and the random force")
ap.add_argument("--force-std", type=float, default=0.05, help="random force on each joint every step (N, N m)")
ap.add_argument("--max-steps", type=int, default=20_000, help="stop after this many steps regardless")
ap.add_argument("--connect-timeout", type=float, default=30.0, help="seconds to wait for the service")
ap.add_argument("--fall", action="store_true", help="do not terminate when the pole falls: let it lie on its stop")
ap.add_argument("--no-limits", action="store_true", help="do not announce the plant's limits to the service")
ap.add_argument("--report", help="write a JSON summary here at the end")
ap.add_argument("--trace", help="write every step (state, input) to this CSV")
args = ap.parse_args()


class CartPole:
    """stabilizer_plant's plant interface (p, r, reset, step) over the env."""

    p = 4
    r = 1

    def __init__(self) -> None:
        self.env = gym.make("InvertedPendulum-v5")
        self.rng = np.random.default_rng(args.seed)
        self.max_abs_angle = 0.0
        self.steps = 0
        self.steps_upright = 0
        self.fell_at = None
        self.trace = open(args.trace, "w") if args.trace else None
        if self.trace:
            self.trace.write("step,cart,angle,cart_vel,angle_vel,u\n")
        # The state map: the upright equilibrium, from the pole body's
        # centre of mass in its joint frame (the hinge turns about y).
        model = self.env.unwrapped.model
        pole = model.body("pole").id
        com_x, com_z = float(model.body_ipos[pole][0]), float(model.body_ipos[pole][2])
        self.equilibrium = np.array([0.0, -math.atan2(com_x, com_z), 0.0, 0.0])

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=args.seed)
        return obs - self.equilibrium

    def step(self, u: np.ndarray) -> np.ndarray:
        data = self.env.unwrapped.data
        data.qfrc_applied[:] = self.rng.normal(0.0, args.force_std, size=data.qfrc_applied.shape)
        obs, _, terminated, _, _ = self.env.step(np.clip(u, -3.0, 3.0).astype(np.float32))
        self.steps += 1
        if self.trace:
            self.trace.write(f"{self.steps},{','.join(f'{v:.6g}' for v in obs)},{float(u[0]):.6g}\n")
            self.trace.flush()
        angle = abs(float(obs[1]))
        self.max_abs_angle = max(self.max_abs_angle, angle)
        if angle < ANGLE_LIMIT and self.fell_at is None:
            self.steps_upright += 1
        elif self.fell_at is None:
            self.fell_at = self.steps
        if terminated and not args.fall:
            raise Terminated(f"the pole fell: |angle| {angle:.3f} rad > {ANGLE_LIMIT} rad", state=obs - self.equilibrium, code=2)
        return obs - self.equilibrium


plant = CartPole()
# The plant's limits in its own units, announced to the service: |cart| <=
# 1 m (the rail), |angle| <= 0.2 rad (the environment's termination), no
# limit on the velocities (0); the environment clips the force to [-3, 3].
limits = {} if args.no_limits else {"state_limits": [1.0, ANGLE_LIMIT, 0.0, 0.0], "input_limits": [3.0]}
summary = run(plant, args.rate_hz, args.loop, max_steps=args.max_steps,
              connect_timeout=args.connect_timeout, domain=args.domain, **limits)
out = summary.to_dict()
out["max_abs_angle"] = plant.max_abs_angle if math.isfinite(plant.max_abs_angle) else None
out["pole_up"] = plant.fell_at is None
out["fell_at_step"] = plant.fell_at
out["steps_upright"] = plant.steps_upright
print(json.dumps(out))
if args.report:
    with open(args.report + ".tmp", "w") as f:
        json.dump(out, f)
    os.replace(args.report + ".tmp", args.report)
