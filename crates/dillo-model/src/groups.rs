//! Training on candidate groups, the states the counterfactual teacher labelled: each group holds
//! z_t and the N candidate chunks of one decision with their q. The targets, the input checks and
//! the loss here are shared by every judge trained on groups (the MLP critic, the student's verdict
//! head and its token verdict), so the judges differ only in the network that gives the logits.
use candle_core::{Device, Tensor};

use crate::{ModelError, Result};

/// One labelled state: z_t, and each candidate's chunk with q.
#[derive(Debug, Clone, PartialEq)]
pub struct QGroup {
    pub latent: Vec<f32>,
    pub chunks: Vec<Vec<f32>>,
    pub q: Vec<f64>,
    /// Per candidate, the mean environment steps from the decision to success over its successful
    /// finishes (`None` where none succeeded); read only with a discount below 1.
    pub steps_to_success: Vec<Option<f64>>,
}

impl QGroup {
    /// Each candidate's training target: `q * discount^steps_to_success`, the discounted success of
    /// the chunk followed by the base policy (with `discount = 1`, q itself). Among candidates that
    /// succeed equally often, the faster one scores higher, so states whose candidates all succeed
    /// (or all fail at the same rate) still say which chunk made more progress.
    pub fn targets(&self, discount: f64) -> Vec<f64> {
        if discount >= 1.0 {
            return self.q.clone();
        }
        self.q
            .iter()
            .zip(&self.steps_to_success)
            .map(|(&q, s)| match s {
                Some(steps) if q > 0.0 => q * discount.powf(*steps),
                _ => q,
            })
            .collect()
    }
}

/// Check that every group has the same number of candidates `n`, q in [0, 1] and usable step
/// counts; returns `n`.
pub fn check_groups(groups: &[QGroup]) -> Result<usize> {
    let n = groups.first().map(|g| g.chunks.len()).unwrap_or(0);
    if n == 0 {
        return Err(ModelError::Invalid(
            "no candidate groups to train on".into(),
        ));
    }
    for (i, g) in groups.iter().enumerate() {
        if g.chunks.len() != n || g.q.len() != n || g.steps_to_success.len() != n {
            return Err(ModelError::Invalid(format!(
                "group {i} has {} candidates, {} q values and {} step counts; every group needs {n}",
                g.chunks.len(),
                g.q.len(),
                g.steps_to_success.len()
            )));
        }
        if g.steps_to_success
            .iter()
            .flatten()
            .any(|s| !(s.is_finite() && *s >= 0.0))
        {
            return Err(ModelError::Invalid(format!(
                "group {i}: steps to success must be finite and >= 0"
            )));
        }
        if g.q
            .iter()
            .any(|q| !(q.is_finite() && (0.0..=1.0).contains(q)))
        {
            return Err(ModelError::Invalid(format!("group {i}: q outside [0, 1]")));
        }
    }
    Ok(n)
}

/// The loss of a judge on groups: soft-target BCE of its logits on the targets (calibrated p ~ q),
/// plus a within-state pairwise logistic loss over the pairs of one state with different targets
/// (what an argmax steerer needs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupLoss {
    /// Weight of the within-group pairwise ranking loss. Default 1.
    pub rank_weight: f64,
    /// Weight of the soft-target BCE on q. Default 1.
    pub q_weight: f64,
    /// Discount of the target per environment step to success ([`QGroup::targets`]), in (0, 1].
    /// Below 1 the ranking loss weighs each pair by its difference in target. Default 1: the
    /// success fraction q alone.
    pub discount: f64,
}

impl Default for GroupLoss {
    fn default() -> Self {
        Self {
            rank_weight: 1.0,
            q_weight: 1.0,
            discount: 1.0,
        }
    }
}

/// Whether `d` is a usable target discount: finite, in (0, 1].
pub(crate) fn discount_in_range(d: f64) -> bool {
    d.is_finite() && d > 0.0 && d <= 1.0
}

impl GroupLoss {
    /// Refuse weights that are negative, not finite or both zero, and a discount outside (0, 1].
    pub fn validate(&self) -> Result<()> {
        let w = (self.rank_weight, self.q_weight);
        if !(w.0.is_finite() && w.1.is_finite() && w.0 >= 0.0 && w.1 >= 0.0 && w.0 + w.1 > 0.0) {
            return Err(ModelError::Invalid(format!(
                "rank weight {} and q weight {} must be finite, >= 0 and not both 0",
                w.0, w.1
            )));
        }
        if !discount_in_range(self.discount) {
            return Err(ModelError::Invalid(format!(
                "discount {} must lie in (0, 1]",
                self.discount
            )));
        }
        Ok(())
    }

    /// The loss of `logit` (b * n, group after group) against `targets` (the same layout).
    pub(crate) fn loss(
        &self,
        logit: &Tensor,
        targets: &[f32],
        b: usize,
        n: usize,
        dev: &Device,
    ) -> Result<Tensor> {
        let y = Tensor::from_vec(targets.to_vec(), b * n, dev)?;
        // soft-target BCE with logits: softplus(x) - y x
        let bce = (softplus(logit)? - (logit * &y)?)?.mean_all()?;
        let mut loss = bce.affine(self.q_weight, 0.0)?;
        if self.rank_weight > 0.0 {
            let (sign, weight) = pair_signs(targets, b, n, self.discount < 1.0);
            let pairs: f32 = weight.iter().sum();
            if pairs > 0.0 {
                let s = Tensor::from_vec(sign, (b, n, n), dev)?;
                let w = Tensor::from_vec(weight, (b, n, n), dev)?;
                let l = logit.reshape((b, n))?;
                let diff = l.unsqueeze(2)?.broadcast_sub(&l.unsqueeze(1)?)?;
                let rank = (softplus(&(diff * &s)?.neg()?)? * w)?
                    .sum_all()?
                    .affine(1.0 / pairs as f64, 0.0)?;
                loss = (loss + rank.affine(self.rank_weight, 0.0)?)?;
            }
        }
        Ok(loss)
    }
}

/// softplus(x) = log(1 + e^x), computed stably.
pub(crate) fn softplus(t: &Tensor) -> Result<Tensor> {
    Ok((t.relu()? + t.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?)
}

/// For the `b` groups of `n` targets in `q`, the pairwise ranking loss's `sign[g, i, j]` =
/// sign(q_i - q_j) (0 on ties) and each pair's weight: 1 for every pair with different targets, or
/// with `weighted` |q_i - q_j| (under a discount, a pair that differs by a step or two weighs little
/// beside one that differs in success).
fn pair_signs(q: &[f32], b: usize, n: usize, weighted: bool) -> (Vec<f32>, Vec<f32>) {
    let mut sign = vec![0f32; b * n * n];
    let mut weight = vec![0f32; b * n * n];
    for g in 0..b {
        for i in 0..n {
            for j in 0..n {
                let dq = q[g * n + i] - q[g * n + j];
                let at = (g * n + i) * n + j;
                sign[at] = if dq > 0.0 {
                    1.0
                } else if dq < 0.0 {
                    -1.0
                } else {
                    0.0
                };
                weight[at] = if weighted { dq.abs() } else { sign[at].abs() };
            }
        }
    }
    (sign, weight)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn group(q: &[f64]) -> QGroup {
        QGroup {
            latent: vec![0.0; 2],
            chunks: q.iter().map(|_| vec![0.0; 3]).collect(),
            q: q.to_vec(),
            steps_to_success: vec![None; q.len()],
        }
    }

    #[test]
    fn the_loss_falls_when_the_logits_order_the_candidates_like_q() {
        let dev = Device::Cpu;
        let targets = [1.0f32, 0.0, 0.5, 0.5];
        let loss = GroupLoss::default();
        let at = |l: [f32; 4]| {
            let t = Tensor::from_vec(l.to_vec(), 4, &dev).unwrap();
            loss.loss(&t, &targets, 2, 2, &dev)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let right = at([2.0, -2.0, 0.0, 0.0]);
        let wrong = at([-2.0, 2.0, 0.0, 0.0]);
        assert!(right < wrong, "{right} vs {wrong}");
        // Only the first group has a pair with different targets: the rank term sees one pair
        // each way, so without the BCE the tied second group adds nothing.
        let rank_only = GroupLoss {
            q_weight: 0.0,
            ..GroupLoss::default()
        };
        let t = Tensor::from_vec(vec![0.0f32, 0.0, 5.0, -5.0], 4, &dev).unwrap();
        let l = rank_only
            .loss(&t, &targets, 2, 2, &dev)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - std::f32::consts::LN_2).abs() < 1e-5, "{l}");
    }

    #[test]
    fn pair_weights_follow_the_target_gap_under_a_discount() {
        let (sign, w) = pair_signs(&[0.9, 0.5], 1, 2, true);
        assert_eq!(sign, vec![0.0, 1.0, -1.0, 0.0]);
        assert!((w[1] - 0.4).abs() < 1e-6 && (w[2] - 0.4).abs() < 1e-6);
        let (_, w) = pair_signs(&[0.9, 0.5], 1, 2, false);
        assert_eq!(w, vec![0.0, 1.0, 1.0, 0.0]);
    }

    #[test]
    fn bad_groups_and_weights_are_refused_by_name() {
        assert!(check_groups(&[]).is_err());
        assert_eq!(check_groups(&[group(&[0.0, 1.0])]).unwrap(), 2);
        let e = check_groups(&[group(&[0.0, 1.0]), group(&[0.5])]).unwrap_err();
        assert!(e.to_string().contains("group 1"), "{e}");
        let e = check_groups(&[group(&[0.0, 1.5])]).unwrap_err();
        assert!(e.to_string().contains("q outside"), "{e}");
        let mut g = group(&[0.5, 0.5]);
        g.steps_to_success[0] = Some(f64::NAN);
        assert!(check_groups(&[g]).is_err());
        for bad in [
            GroupLoss {
                rank_weight: -1.0,
                ..GroupLoss::default()
            },
            GroupLoss {
                rank_weight: 0.0,
                q_weight: 0.0,
                ..GroupLoss::default()
            },
            GroupLoss {
                discount: 0.0,
                ..GroupLoss::default()
            },
            GroupLoss {
                discount: f64::NAN,
                ..GroupLoss::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        GroupLoss::default().validate().unwrap();
    }
}
