//! Each right-hand side against values derived independently of the implementation.

use lilad_systems::models::{Microgrid, ModelSpec, ReactionDiffusion, VectorField};
use lilad_systems::{Scheme, SystemSpec};

fn field(spec: &SystemSpec, params: &[f64]) -> lilad_systems::models::Model {
    spec.model.instantiate(params)
}

fn eval(spec: &SystemSpec, params: &[f64], x: &[f64]) -> Vec<f64> {
    let mut dx = vec![0.0; x.len()];
    field(spec, params).eval(x, &mut dx);
    dx
}

fn assert_close(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "component {i}: {x} vs {y}"
        );
    }
}

#[test]
fn simple_pendulum_matches_hand_values() {
    let spec = SystemSpec::builtin("sp").unwrap();
    // -(g/l) sin(0.5) - b/(m l^2) * 0.2 with (g, l, b, m) = (9.8, 3, 0.5, 1), evaluated by hand.
    assert_close(
        &eval(&spec, &[9.8, 3.0, 0.5], &[0.5, 0.2]),
        &[0.2, -1.5772345372181744],
        1e-14,
    );
}

/// The double pendulum from its Lagrangian: solve the 2x2 mass-matrix system
/// `M(q) q'' = tau(q, q')` for the accelerations, then add the joint damping.
fn double_pendulum_lagrange(p: &[f64], x: &[f64]) -> [f64; 4] {
    let (g, l1, l2, m1, m2, b1, b2) = (p[0], p[1], p[2], p[3], p[4], p[5], p[6]);
    let (t1, w1, t2, w2) = (x[0], x[1], x[2], x[3]);
    let d = t1 - t2;
    // (m1 + m2) l1 a1 + m2 l2 cos(d) a2 = -m2 l2 w2^2 sin(d) - (m1 + m2) g sin(t1)
    // l1 cos(d) a1 + l2 a2            =  l1 w1^2 sin(d) - g sin(t2)
    let (a11, a12, r1) = (
        (m1 + m2) * l1,
        m2 * l2 * d.cos(),
        -m2 * l2 * w2 * w2 * d.sin() - (m1 + m2) * g * t1.sin(),
    );
    let (a21, a22, r2) = (l1 * d.cos(), l2, l1 * w1 * w1 * d.sin() - g * t2.sin());
    let det = a11 * a22 - a12 * a21;
    let acc1 = (r1 * a22 - a12 * r2) / det;
    let acc2 = (a11 * r2 - a21 * r1) / det;
    [w1, acc1 - b1 * w1, w2, acc2 - b2 * w2]
}

#[test]
fn double_pendulum_matches_lagrange_equations() {
    let spec = SystemSpec::builtin("dp").unwrap();
    let params = [
        [9.8, 3.0, 3.0, 1.0, 1.0, 0.5, 0.5],
        [9.1, 2.2, 3.7, 0.8, 1.4, 0.4, 0.6],
    ];
    let states = [
        [0.3, -0.2, -0.5, 0.7],
        [1.2, 0.9, -0.4, -1.1],
        [0.0, 0.0, 0.0, 0.0],
        [-2.0, 0.5, 2.5, 0.1],
    ];
    for p in &params {
        for x in &states {
            assert_close(&eval(&spec, p, x), &double_pendulum_lagrange(p, x), 1e-12);
        }
    }
}

#[test]
fn seir_matches_hand_values_and_conserves_populations() {
    let spec = SystemSpec::builtin("seir").unwrap();
    let x = [0.4, 0.05, 0.1, -0.55, 0.3, 0.02, 0.08, -0.4];
    let dx = eval(&spec, &[0.2, 0.2, 0.75, 0.75], &x);
    let by_hand = [
        -0.04832, -0.00168, -0.065, 0.115, -0.0351, 0.0011, -0.056, 0.09,
    ];
    assert_close(&dx, &by_hand, 1e-12);
    assert!((dx[..4].iter().sum::<f64>()).abs() < 1e-15);
    assert!((dx[4..].iter().sum::<f64>()).abs() < 1e-15);
}

/// A minimal complex number for an independent power-flow evaluation.
#[derive(Clone, Copy)]
struct C(f64, f64);
impl C {
    fn mul(self, o: C) -> C {
        C(self.0 * o.0 - self.1 * o.1, self.0 * o.1 + self.1 * o.0)
    }
    fn conj(self) -> C {
        C(self.0, -self.1)
    }
    fn inv(self) -> C {
        let n = self.0 * self.0 + self.1 * self.1;
        C(self.0 / n, -self.1 / n)
    }
}

/// `P = Re(V .* conj(Y V))` with `V_i = E_i exp(j delta_i)`, Y assembled from the line list.
fn active_power(net: &lilad_systems::models::MicrogridNetwork, delta: &[f64]) -> Vec<f64> {
    let n = net.inertia.len();
    let mut y = vec![C(0.0, 0.0); n * n];
    for line in &net.lines {
        let (a, b) = (line.from - 1, line.to - 1);
        let ya = C(line.r, line.x).inv();
        for (i, k) in [(a, b), (b, a)] {
            y[i * n + k] = C(y[i * n + k].0 - ya.0, y[i * n + k].1 - ya.1);
            y[i * n + i] = C(y[i * n + i].0 + ya.0, y[i * n + i].1 + ya.1);
        }
    }
    let v: Vec<C> = (0..n)
        .map(|i| {
            C(
                net.voltages[i] * delta[i].cos(),
                net.voltages[i] * delta[i].sin(),
            )
        })
        .collect();
    (0..n)
        .map(|i| {
            let mut current = C(0.0, 0.0);
            for k in 0..n {
                let t = y[i * n + k].mul(v[k]);
                current = C(current.0 + t.0, current.1 + t.1);
            }
            v[i].mul(current.conj()).0
        })
        .collect()
}

#[test]
fn microgrid_matches_complex_power_flow() {
    let spec = SystemSpec::builtin("mg").unwrap();
    let ModelSpec::Microgrid(net) = &spec.model else {
        panic!("mg is a microgrid")
    };
    let admittance = net.admittance();
    // The network data's conductances and admittance angles as published.
    let expected_g = [1.0918, 0.8316, 1.0073, 0.7876, 0.8009];
    for (g, e) in admittance.conductance.iter().zip(expected_g) {
        assert!((g - e).abs() < 1e-4, "G_ii {g} vs {e}");
    }
    for (m, a) in admittance
        .magnitude
        .iter()
        .zip(&admittance.angle)
        .enumerate()
        .filter_map(|(i, (m, a))| (i / 5 != i % 5 && *m > 0.0).then_some((m, a)))
    {
        assert!(*m > 0.0 && (2.39..2.53).contains(a), "gamma_ik = {a}");
    }
    let droop = [2.1, 1.8, 2.4, 1.9, 2.0];
    let grid = Microgrid::new(net, &droop);
    for x in [
        [0.1, -0.2, 0.05, 0.3, -0.1],
        [0.0; 5],
        [-0.4, 0.4, -0.3, 0.2, 0.1],
    ] {
        let delta: Vec<f64> = net
            .set_point_angles
            .iter()
            .zip(&x)
            .map(|(s, v)| s + v)
            .collect();
        let (p, p_star) = (
            active_power(net, &delta),
            active_power(net, &net.set_point_angles),
        );
        let expected: Vec<f64> = (0..5)
            .map(|i| (-droop[i] * x[i] - (p[i] - p_star[i])) / net.inertia[i])
            .collect();
        let mut dx = vec![0.0; 5];
        grid.eval(&x, &mut dx);
        assert_close(&dx, &expected, 1e-12);
    }
}

#[test]
fn pde_field_is_the_laplacian_plus_reaction() {
    let spec = SystemSpec::builtin("pde").unwrap();
    let l = ReactionDiffusion::laplacian_matrix(10, 1.0);
    let alpha = 1.37;
    let u: Vec<f64> = (0..100)
        .map(|i| ((i * 37 % 101) as f64 / 50.0 - 1.0) * 0.8)
        .collect();
    let expected: Vec<f64> = (0..100)
        .map(|i| {
            alpha * (0..100).map(|j| l[i * 100 + j] * u[j]).sum::<f64>()
                - u[i] * (1.0 + u[i] * u[i])
        })
        .collect();
    assert_close(&eval(&spec, &[alpha], &u), &expected, 1e-12);

    // One sample is exactly one explicit Euler step u + dt F(u).
    assert_eq!(spec.discretisation.scheme, Scheme::Euler);
    assert_eq!(spec.discretisation.substeps, 1);
    let task = spec.task(&[alpha]).unwrap();
    let dt = spec.discretisation.dt;
    let euler: Vec<f64> = u.iter().zip(&expected).map(|(u, f)| u + dt * f).collect();
    assert_close(&task.step(&u), &euler, 1e-14);
}

#[test]
fn laplacian_is_symmetric_negative_definite_with_the_known_spectrum() {
    let n = 10;
    let l = ReactionDiffusion::laplacian_matrix(n, 1.0);
    let d = n * n;
    for i in 0..d {
        for j in 0..d {
            assert_eq!(
                l[i * d + j],
                l[j * d + i],
                "L is not symmetric at ({i}, {j})"
            );
        }
    }
    let m = faer::Mat::<f64>::from_fn(d, d, |i, j| l[i * d + j]);
    let mut eig = m.self_adjoint_eigenvalues(faer::Side::Lower).unwrap();
    eig.sort_by(f64::total_cmp);
    // Dirichlet Laplacian on an n x n grid: -4 (sin^2(p pi / 2(n+1)) + sin^2(q pi / 2(n+1))).
    let mut analytic: Vec<f64> = (1..=n)
        .flat_map(|p| (1..=n).map(move |q| (p, q)))
        .map(|(p, q)| {
            let s = |k: usize| {
                (k as f64 * std::f64::consts::PI / (2.0 * (n + 1) as f64))
                    .sin()
                    .powi(2)
            };
            -4.0 * (s(p) + s(q))
        })
        .collect();
    analytic.sort_by(f64::total_cmp);
    assert!(
        eig.iter().all(|&e| e < 0.0),
        "largest eigenvalue {}",
        eig[d - 1]
    );
    assert_close(&eig, &analytic, 1e-10);
}
