"""The smallest external plant: x(t+1) = A x(t) + B u(t) + noise, 3 states,
2 inputs, open-loop unstable. Start `stabilizer run --plant external --loop
lab`, then `python examples/minimal_plant.py`."""
import sys

import numpy as np
from stabilizer_plant import run_plant

A = np.array([[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.3, 0.0, 1.1]])
B = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
rng = np.random.default_rng(1)
x = np.zeros(3)


def step(u):
    global x
    x = A @ x + B @ u + 0.01 * rng.standard_normal(3)
    return x


loop = sys.argv[1] if len(sys.argv) > 1 else "lab"
print(run_plant(step, p=3, r=2, rate_hz=400, loop=loop))
