"""Energy drift of passive RK4 runs over 10 s at each system's dt, from three starts.

Prints max|E(t) - E(0)| relative to the largest kinetic energy of the run, and the peak
joint speed, for: released from horizontal (violent, chaotic for multi-link systems),
hanging with 0.1 rad offsets (the regime of the task's start), upright with 0.1 rad offsets.

    .venv/bin/python benchmarks/energy_drift.py
"""

import warnings

import numpy as np

from physmbrl import paper
from physmbrl.physics.system import load_system
from physmbrl.physics.sim import Simulator, rollout


def starts(s):
    first = np.arange(s.n) == s.revolute_idx[0]
    poles = 0.1 * s.revolute.astype(float)
    return {"horizontal": np.where(first, np.pi / 2, 0.0), "hanging+0.1": poles + np.where(first, np.pi, 0.0),
            "upright+0.1": poles}


def main():
    print(f"{'system':<10} {'start':<12} {'drift / max KE':>15} {'max |qdot|':>11}")
    for name in paper.SYSTEMS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = load_system(name)
        sim = Simulator(s)
        v0 = np.ones(s.n) if s.gravity == 0 else np.zeros(s.n)  # the reacher needs a push
        for label, q0 in starts(s).items():
            tr = rollout(sim, q0, v0, np.zeros((int(round(10 / s.dt)), s.n)))
            ke = np.array([s.kinetic_energy(a, b) for a, b in zip(tr["q"], tr["v"])])
            drift = np.abs(tr["energy"] - tr["energy"][0]).max() / ke.max()
            print(f"{name:<10} {label:<12} {drift:>15.2e} {np.abs(tr['v']).max():>11.1f}")


if __name__ == "__main__":
    main()
