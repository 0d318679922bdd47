//! A small dense Levenberg–Marquardt solver for the calibration procedures' nonlinear least
//! squares: camera intrinsics, board poses, the turntable axis, and whatever else needs to
//! minimise a sum of squared residuals over a few hundred parameters.
//!
//! It is not a sparse bundle adjuster: the Jacobian is a dense `residuals × parameters` matrix
//! and each step solves the damped normal equations by Cholesky. At calibration sizes (a few
//! thousand residuals, ~150 parameters) that costs milliseconds per iteration.
//!
//! The damping is Marquardt's (scaled by the diagonal of JᵀJ, so parameters of very different
//! magnitudes — focal lengths in pixels, distortion coefficients near 0.1 — are treated alike),
//! updated by Nielsen's gain-ratio rule.

use nalgebra::{DMatrix, DVector};

/// A nonlinear least-squares problem: find the parameters minimising `Σ rᵢ(p)²`.
pub trait LeastSquaresProblem {
    /// Number of residuals (fixed for the problem).
    fn residual_count(&self) -> usize;

    /// Writes the residuals at `parameters` into `residuals` (length [`residual_count`]).
    /// Returns `false` where the parameters lie outside the model's domain (e.g. a point
    /// behind the camera); the solver then rejects the step that led there.
    ///
    /// [`residual_count`]: LeastSquaresProblem::residual_count
    fn residuals(&self, parameters: &DVector<f64>, residuals: &mut DVector<f64>) -> bool;

    /// Writes the Jacobian `∂rᵢ/∂pⱼ` at `parameters` into `jacobian` (residuals × parameters).
    /// The default takes central differences over every parameter; problems with block
    /// structure override it to perturb only the residuals a parameter touches.
    fn jacobian(&self, parameters: &DVector<f64>, jacobian: &mut DMatrix<f64>) -> bool {
        central_difference_jacobian(self, parameters, jacobian)
    }
}

/// Central-difference step for a parameter of value `x`: ∛ε scaled by the parameter's size,
/// which balances truncation against rounding error for a central difference.
pub fn difference_step(x: f64) -> f64 {
    f64::EPSILON.cbrt() * x.abs().max(1.0)
}

/// The Jacobian of any problem by central differences over every parameter; one-sided where
/// one side of a parameter leaves the problem's domain (a parameter at its boundary).
pub fn central_difference_jacobian<P: LeastSquaresProblem + ?Sized>(
    problem: &P,
    parameters: &DVector<f64>,
    jacobian: &mut DMatrix<f64>,
) -> bool {
    let m = problem.residual_count();
    let mut plus = DVector::zeros(m);
    let mut minus = DVector::zeros(m);
    let mut centre: Option<DVector<f64>> = None;
    let mut shifted = parameters.clone();
    for j in 0..parameters.len() {
        let h = difference_step(parameters[j]);
        shifted[j] = parameters[j] + h;
        let ok_plus = problem.residuals(&shifted, &mut plus);
        shifted[j] = parameters[j] - h;
        let ok_minus = problem.residuals(&shifted, &mut minus);
        shifted[j] = parameters[j];
        if ok_plus && ok_minus {
            jacobian.set_column(j, &((&plus - &minus) / (2.0 * h)));
            continue;
        }
        if !(ok_plus || ok_minus) {
            return false;
        }
        if centre.is_none() {
            let mut at_parameters = DVector::zeros(m);
            if !problem.residuals(parameters, &mut at_parameters) {
                return false;
            }
            centre = Some(at_parameters);
        }
        let Some(at_parameters) = centre.as_ref() else {
            return false;
        };
        let column = if ok_plus {
            (&plus - at_parameters) / h
        } else {
            (at_parameters - &minus) / h
        };
        jacobian.set_column(j, &column);
    }
    true
}

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmOptions {
    /// Most Jacobian evaluations (outer iterations).
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction of it.
    pub cost_tolerance: f64,
    /// Stop when a step is shorter than this fraction of the parameter vector's norm.
    pub step_tolerance: f64,
    /// Stop when the largest gradient component `|Jᵀr|` is below this.
    pub gradient_tolerance: f64,
    /// Initial damping, relative to the diagonal of JᵀJ.
    pub initial_damping: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            cost_tolerance: 1e-12,
            step_tolerance: 1e-12,
            gradient_tolerance: 1e-14,
            initial_damping: 1e-3,
        }
    }
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// The relative cost decrease fell below [`LmOptions::cost_tolerance`].
    CostConverged,
    /// The step fell below [`LmOptions::step_tolerance`].
    StepConverged,
    /// The gradient fell below [`LmOptions::gradient_tolerance`] (or the cost reached zero).
    GradientConverged,
    /// No step lowered the cost even at maximal damping: the parameters are at a minimum to
    /// the precision of the residuals.
    NoFurtherDecrease,
    /// [`LmOptions::max_iterations`] ran out first.
    MaxIterations,
}

/// The result of a solve.
#[derive(Debug, Clone)]
pub struct LmSolution {
    /// The parameters at the minimum found.
    pub parameters: DVector<f64>,
    /// Residuals at `parameters`.
    pub residuals: DVector<f64>,
    /// `Σ rᵢ²` at `parameters`.
    pub cost: f64,
    /// `JᵀJ` at `parameters` (the Gauss–Newton normal matrix), for covariances.
    pub normal_matrix: DMatrix<f64>,
    /// Jacobian evaluations made.
    pub iterations: usize,
    /// Why it stopped.
    pub termination: Termination,
}

impl LmSolution {
    /// Whether the solver stopped on a convergence criterion rather than the iteration limit.
    pub fn converged(&self) -> bool {
        self.termination != Termination::MaxIterations
    }

    /// Covariance of the parameters, `s²·(JᵀJ)⁻¹` with `s² = cost / (m − n)` the residual
    /// variance; `None` where the problem has no redundancy or JᵀJ is singular (a gauge freedom).
    pub fn covariance(&self) -> Option<DMatrix<f64>> {
        let (m, n) = (self.residuals.len(), self.parameters.len());
        if m <= n {
            return None;
        }
        let variance = self.cost / (m - n) as f64;
        let inverse = self.normal_matrix.clone().cholesky()?.inverse();
        Some(inverse * variance)
    }
}

/// Why no solution could be attempted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LmError {
    /// The residuals are undefined (or not finite) at the initial parameters.
    #[error("the residuals are undefined or not finite at the initial parameters")]
    InvalidStart,
    /// The Jacobian could not be evaluated at an accepted point.
    #[error("the Jacobian is undefined or not finite at iteration {iteration}")]
    InvalidJacobian {
        /// The outer iteration where it happened.
        iteration: usize,
    },
}

/// Damping beyond which no step can lower the cost: the step is then ~1e-16 of the gradient
/// step, below the rounding of the residuals.
const MAX_DAMPING: f64 = 1e16;

/// Floor for a zero diagonal entry of JᵀJ, relative to the largest, so a parameter the
/// residuals do not depend on still gets damped instead of making the system singular.
const DIAGONAL_FLOOR: f64 = 1e-12;

/// Minimises `Σ rᵢ(p)²` from `initial`.
pub fn minimise<P: LeastSquaresProblem + ?Sized>(
    problem: &P,
    initial: DVector<f64>,
    options: &LmOptions,
) -> Result<LmSolution, LmError> {
    let m = problem.residual_count();
    let n = initial.len();
    let mut parameters = initial;
    let mut residuals = DVector::zeros(m);
    if !problem.residuals(&parameters, &mut residuals) || !all_finite(&residuals) {
        return Err(LmError::InvalidStart);
    }
    let mut cost = residuals.norm_squared();
    let mut jacobian = DMatrix::zeros(m, n);
    let mut trial_residuals = DVector::zeros(m);
    let mut damping = options.initial_damping;
    let mut growth = 2.0;
    let mut iterations = 0;
    let termination = loop {
        if iterations >= options.max_iterations {
            break Termination::MaxIterations;
        }
        if !problem.jacobian(&parameters, &mut jacobian) || !jacobian.iter().all(|v| v.is_finite())
        {
            return Err(LmError::InvalidJacobian {
                iteration: iterations,
            });
        }
        iterations += 1;
        let (normal, gradient) = normal_equations(&jacobian, &residuals);
        if cost == 0.0 || gradient.amax() <= options.gradient_tolerance {
            break Termination::GradientConverged;
        }
        let largest_diagonal = normal.diagonal().amax();
        let scale: DVector<f64> = normal
            .diagonal()
            .map(|d| d.max(DIAGONAL_FLOOR * largest_diagonal));
        // Inner loop: raise the damping until a step lowers the cost.
        let outcome = loop {
            if damping > MAX_DAMPING {
                break None;
            }
            let mut damped = normal.clone();
            for i in 0..n {
                damped[(i, i)] += damping * scale[i];
            }
            let Some(cholesky) = damped.cholesky() else {
                damping *= growth;
                growth *= 2.0;
                continue;
            };
            let step = cholesky.solve(&-&gradient);
            if step.norm() <= options.step_tolerance * (parameters.norm() + options.step_tolerance)
            {
                break Some(Err(Termination::StepConverged));
            }
            let trial = &parameters + &step;
            let valid =
                problem.residuals(&trial, &mut trial_residuals) && all_finite(&trial_residuals);
            let trial_cost = if valid {
                trial_residuals.norm_squared()
            } else {
                f64::INFINITY
            };
            // Reduction the linear model predicts for ½Σr², doubled to match `cost`.
            let predicted = -(2.0 * gradient.dot(&step) + step.dot(&(&normal * &step)));
            if trial_cost < cost && predicted > 0.0 {
                let gain = (cost - trial_cost) / predicted;
                damping *= (1.0 - (2.0 * gain - 1.0).powi(3)).max(1.0 / 3.0);
                growth = 2.0;
                break Some(Ok((trial, trial_cost)));
            }
            damping *= growth;
            growth *= 2.0;
        };
        match outcome {
            None => break Termination::NoFurtherDecrease,
            Some(Err(termination)) => break termination,
            Some(Ok((trial, trial_cost))) => {
                let decrease = cost - trial_cost;
                parameters = trial;
                std::mem::swap(&mut residuals, &mut trial_residuals);
                cost = trial_cost;
                if decrease <= options.cost_tolerance * (cost + decrease) {
                    break Termination::CostConverged;
                }
            }
        }
    };
    // The normal matrix at the final parameters (the loop's last one may predate the last step).
    if problem.jacobian(&parameters, &mut jacobian) && jacobian.iter().all(|v| v.is_finite()) {
        let (normal_matrix, _) = normal_equations(&jacobian, &residuals);
        Ok(LmSolution {
            parameters,
            residuals,
            cost,
            normal_matrix,
            iterations,
            termination,
        })
    } else {
        Err(LmError::InvalidJacobian {
            iteration: iterations,
        })
    }
}

/// `JᵀJ` and `Jᵀr`. Transposing first lets nalgebra hand the product to its blocked matrix
/// multiply; `tr_mul` takes one dot product per entry, several times slower at these sizes.
fn normal_equations(
    jacobian: &DMatrix<f64>,
    residuals: &DVector<f64>,
) -> (DMatrix<f64>, DVector<f64>) {
    let transposed = jacobian.transpose();
    (&transposed * jacobian, &transposed * residuals)
}

fn all_finite(values: &DVector<f64>) -> bool {
    values.iter().all(|v| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rosenbrock's valley as least squares: r = (10(y − x²), 1 − x); minimum at (1, 1).
    struct Rosenbrock;

    impl LeastSquaresProblem for Rosenbrock {
        fn residual_count(&self) -> usize {
            2
        }
        fn residuals(&self, p: &DVector<f64>, r: &mut DVector<f64>) -> bool {
            r[0] = 10.0 * (p[1] - p[0] * p[0]);
            r[1] = 1.0 - p[0];
            true
        }
    }

    /// y = a·exp(b·t) sampled without noise; only positive a is in the domain, to exercise
    /// rejected steps.
    struct ExponentialFit {
        samples: Vec<(f64, f64)>,
    }

    impl LeastSquaresProblem for ExponentialFit {
        fn residual_count(&self) -> usize {
            self.samples.len()
        }
        fn residuals(&self, p: &DVector<f64>, r: &mut DVector<f64>) -> bool {
            if p[0] <= 0.0 {
                return false;
            }
            for (i, (t, y)) in self.samples.iter().enumerate() {
                r[i] = p[0] * (p[1] * t).exp() - y;
            }
            true
        }
    }

    #[test]
    fn rosenbrock_converges_to_its_minimum_from_the_classic_start() {
        let solution = minimise(
            &Rosenbrock,
            DVector::from_vec(vec![-1.2, 1.0]),
            &LmOptions::default(),
        )
        .unwrap();
        assert!(solution.converged(), "{:?}", solution.termination);
        assert!((solution.parameters[0] - 1.0).abs() < 1e-8, "{solution:?}");
        assert!((solution.parameters[1] - 1.0).abs() < 1e-8, "{solution:?}");
        assert!(solution.cost < 1e-16);
    }

    #[test]
    fn an_exponential_fit_recovers_its_parameters_and_a_sensible_covariance() {
        let samples: Vec<(f64, f64)> = (0..20)
            .map(|i| {
                let t = i as f64 * 0.1;
                // A deterministic ±0.01 wiggle as "noise", so the covariance is non-zero.
                let wiggle = if i % 2 == 0 { 0.01 } else { -0.01 };
                (t, 2.5 * (-1.3 * t).exp() + wiggle)
            })
            .collect();
        let problem = ExponentialFit { samples };
        let solution = minimise(
            &problem,
            DVector::from_vec(vec![1.0, 0.0]),
            &LmOptions::default(),
        )
        .unwrap();
        assert!(solution.converged());
        assert!((solution.parameters[0] - 2.5).abs() < 0.02, "{solution:?}");
        assert!((solution.parameters[1] + 1.3).abs() < 0.02, "{solution:?}");
        let covariance = solution.covariance().unwrap();
        let std_a = covariance[(0, 0)].sqrt();
        // Noise 0.01 on 20 samples: the amplitude is known to a few thousandths.
        assert!(std_a > 1e-4 && std_a < 0.02, "std(a) = {std_a}");
    }

    /// r = p + 1, defined only for p > 0: the unconstrained minimum lies outside the domain,
    /// so every step towards it that crosses 0 must be rejected.
    struct MinimumOutsideDomain;

    impl LeastSquaresProblem for MinimumOutsideDomain {
        fn residual_count(&self) -> usize {
            1
        }
        fn residuals(&self, p: &DVector<f64>, r: &mut DVector<f64>) -> bool {
            r[0] = p[0] + 1.0;
            p[0] > 0.0
        }
    }

    #[test]
    fn steps_out_of_the_domain_are_rejected_not_taken() {
        let solution = minimise(
            &MinimumOutsideDomain,
            DVector::from_element(1, 2.0),
            &LmOptions::default(),
        )
        .unwrap();
        assert!(solution.parameters[0] > 0.0, "{solution:?}");
        assert!(solution.parameters[0] < 1e-3, "{solution:?}");
        assert!(solution.converged());
    }

    #[test]
    fn a_far_start_still_reaches_the_exponential() {
        let samples: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 5.0)).collect();
        let problem = ExponentialFit { samples };
        let solution = minimise(
            &problem,
            DVector::from_vec(vec![0.01, 0.5]),
            &LmOptions::default(),
        )
        .unwrap();
        assert!(solution.parameters[0] > 0.0);
        assert!((solution.parameters[0] - 5.0).abs() < 1e-6, "{solution:?}");
        assert!(solution.parameters[1].abs() < 1e-6, "{solution:?}");
    }

    #[test]
    fn an_undefined_start_is_an_error() {
        let problem = ExponentialFit {
            samples: vec![(0.0, 1.0)],
        };
        let error = minimise(
            &problem,
            DVector::from_vec(vec![-1.0, 0.0]),
            &LmOptions::default(),
        )
        .unwrap_err();
        assert_eq!(error, LmError::InvalidStart);
    }

    #[test]
    fn the_iteration_limit_is_reported_as_not_converged() {
        let options = LmOptions {
            max_iterations: 2,
            ..LmOptions::default()
        };
        let solution = minimise(&Rosenbrock, DVector::from_vec(vec![-1.2, 1.0]), &options).unwrap();
        assert_eq!(solution.termination, Termination::MaxIterations);
        assert!(!solution.converged());
        assert_eq!(solution.iterations, 2);
    }
}
