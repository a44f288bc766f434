//! Human and JSON reports.

use nalgebra::DMatrix;

use crate::math::dare::DareSolution;

/// Row-major nested arrays.
pub fn matrix_rows(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows()).map(|i| m.row(i).iter().copied().collect()).collect()
}

/// `{"k": [[..]], "l": [[..]], "spectral_radius": x}`.
pub fn lqr_json(sol: &DareSolution) -> String {
    serde_json::json!({
        "k": matrix_rows(&sol.k),
        "l": matrix_rows(&sol.l),
        "spectral_radius": sol.closed_loop_rho,
        "residual": sol.residual,
        "iterations": sol.iterations,
    })
    .to_string()
}

/// A matrix as aligned text rows.
pub fn format_matrix(m: &DMatrix<f64>, indent: &str) -> String {
    let mut s = String::new();
    for i in 0..m.nrows() {
        s.push_str(indent);
        for j in 0..m.ncols() {
            s.push_str(&format!("{:>10.4}", m[(i, j)]));
        }
        s.push('\n');
    }
    s
}

/// K, L and the closed-loop spectral radius, for people.
pub fn lqr_text(sol: &DareSolution) -> String {
    format!(
        "K (stabilizing Riccati solution):\n{}L = -(B'KB + R)^-1 B'KA (apply u = L x):\n{}closed-loop spectral radius rho(A + B L) = {:.4}\n(relative residual {:.1e}, {} doubling steps)\n",
        format_matrix(&sol.k, "  "),
        format_matrix(&sol.l, "  "),
        sol.closed_loop_rho,
        sol.residual,
        sol.iterations
    )
}
