"""Two inverted pendulums coupled by a spring, each driven by its own torque
motor: 4 states (two angles and angular velocities), 2 inputs, open-loop
unstable, linearized about upright and discretized exactly (zero-order
hold) in pure Python. Shared by external_plant.py; `python3
pendulums_model.py` prints it as a stabilizer system file."""

MASS, LENGTH, G, SPRING, DAMPING = 1.0, 1.0, 9.81, 2.0, 0.05
UNIT = 5.0  # one input unit is 5 N m of motor torque
DT = 0.05


def continuous():
    """(A, B) of x' = A x + B u, x = [angle1, rate1, angle2, rate2], u = [torque1, torque2]."""
    inertia = MASS * LENGTH * LENGTH
    g, k, c = G / LENGTH, SPRING / inertia, DAMPING / inertia
    a = [
        [0.0, 1.0, 0.0, 0.0],
        [g - k, -c, k, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [k, 0.0, g - k, -c],
    ]
    b = [[0.0, 0.0], [UNIT / inertia, 0.0], [0.0, 0.0], [0.0, UNIT / inertia]]
    return a, b


def matmul(x, y):
    return [[sum(x[i][k] * y[k][j] for k in range(len(y))) for j in range(len(y[0]))] for i in range(len(x))]


def discretize(a, b, dt, terms=30):
    """A_d = exp(A dt), B_d = sum_k A^k dt^(k+1) / (k+1)! B (the series converges fast: A dt is small)."""
    n = len(a)
    ad = [[float(i == j) for j in range(n)] for i in range(n)]
    s = [[dt * float(i == j) for j in range(n)] for i in range(n)]
    term = [[float(i == j) for j in range(n)] for i in range(n)]
    fact = 1.0
    for k in range(1, terms):
        term = matmul(term, a)
        fact *= k
        for i in range(n):
            for j in range(n):
                ad[i][j] += term[i][j] * dt**k / fact
                s[i][j] += term[i][j] * dt ** (k + 1) / (fact * (k + 1))
    return ad, matmul(s, b)


def model():
    return discretize(*continuous(), DT)


if __name__ == "__main__":
    ad, bd = model()

    def rows(mat):
        return "[\n" + ",\n".join("  [" + ", ".join(repr(float(v)) for v in r) + "]" for r in mat) + ",\n]"

    eye = lambda n: [[float(i == j) for j in range(n)] for i in range(n)]
    print(f"# Two spring-coupled inverted pendulums, dt = {DT} s (examples/pendulums_model.py)")
    print("a = " + rows(ad))
    print("b = " + rows(bd))
    print("q = " + rows(eye(4)))
    print("r = " + rows(eye(2)))
    print("noise_std = 0.01")
    print("x0 = [0.05, 0.0, -0.03, 0.0]")
