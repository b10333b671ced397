//! NFQ learns on problems whose answer is known; its targets are what the docs say.

use pve::data::task::Task;
use pve::model::rprop::{Rprop, STEP_MIN};
use pve::stages::nfq::algorithm::{self, Env, NfqConfig, Outcome, QNet, Transition};

/// A chain of `n` cells; actions left / stay / right; reward pos / (n - 1) per decision (1 in
/// the last cell). From cell 0 the optimal policy walks right and then stays.
struct Chain {
    n: usize,
    pos: usize,
    horizon: usize,
}

impl Chain {
    fn state(&self) -> Vec<f32> {
        (0..self.n).map(|i| if i == self.pos { 1.0 } else { 0.0 }).collect()
    }
}

impl Env for Chain {
    fn state_dim(&self) -> usize {
        self.n
    }
    fn n_actions(&self) -> usize {
        3
    }
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn max_cost(&self) -> f64 {
        self.horizon as f64
    }
    fn reset(&mut self) -> anyhow::Result<Vec<f32>> {
        self.pos = 0;
        Ok(self.state())
    }
    fn reset_random(&mut self, rng: &mut rand_chacha::ChaCha8Rng) -> anyhow::Result<Vec<f32>> {
        use rand::Rng;
        self.pos = rng.random_range(0..self.n);
        Ok(self.state())
    }
    fn goal_state(&mut self, _rng: &mut rand_chacha::ChaCha8Rng) -> anyhow::Result<Vec<f32>> {
        self.pos = self.n - 1;
        Ok(self.state())
    }
    fn step(&mut self, action: usize) -> anyhow::Result<Outcome> {
        self.pos = match action {
            0 => self.pos.saturating_sub(1),
            1 => self.pos,
            _ => (self.pos + 1).min(self.n - 1),
        };
        let reward = self.pos as f64 / (self.n - 1) as f64;
        Ok(Outcome { state: self.state(), reward, rescaled: reward - 1.0 })
    }
}

#[test]
fn nfq_learns_the_optimal_policy_of_a_chain() {
    let mut env = Chain { n: 6, pos: 0, horizon: 12 };
    let cfg = NfqConfig {
        preset: "paper".into(),
        epochs: 30,
        hidden: 32,
        epsilon: 0.3,
        fit_epochs: 30,
        ..Default::default()
    };
    let (q, curve) = algorithm::run_trial(&mut env, &cfg, 0, &mut |_| {}).unwrap();
    // Optimal return: 0.2 + 0.4 + 0.6 + 0.8 walking to the end, then 8 decisions at 1.
    let optimal = 10.0;
    let last = curve.last().unwrap();
    assert!((last.ret - optimal).abs() < 1e-9, "greedy return after training: {curve:?}");
    assert!(curve[0].ret < optimal - 1.0, "the first epoch's policy is already optimal");
    assert_eq!(curve[0].transitions, 12);
    for pos in 0..5 {
        let mut s = vec![0.0f32; 6];
        s[pos] = 1.0;
        assert_eq!(q.greedy(&s).unwrap(), 2, "cell {pos}: the optimal action is right");
    }
    // A network that was never fitted does not know this (the test can fail).
    let untrained = QNet::new(6, 32, 2, 3, 12.0, 0).unwrap();
    let wrong = (0..5)
        .filter(|&p| {
            let mut s = vec![0.0f32; 6];
            s[p] = 1.0;
            untrained.greedy(&s).unwrap() != 2
        })
        .count();
    assert!(wrong > 0, "the untrained network already walks right everywhere");
}

#[test]
fn nfq_trials_are_reproducible() {
    let cfg = NfqConfig { epochs: 4, hidden: 16, hints: 2, ..Default::default() };
    let run = || {
        let mut env = Chain { n: 4, pos: 0, horizon: 6 };
        let (_, r) = algorithm::run_trial(&mut env, &cfg, 3, &mut |_| {}).unwrap();
        r.into_iter().map(|e| (e.ret, e.loss, e.transitions)).collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn targets_are_reward_plus_best_next_q_clamped() {
    let q = QNet::new(2, 8, 2, 3, 10.0, 1).unwrap();
    let next = vec![0.5f32, -0.25];
    let qn = q.q_values(&next, 2).unwrap();
    let best = qn.iter().copied().fold(f32::MIN, f32::max) as f64;
    let batch = vec![
        Transition { state: vec![0.0, 0.0], action: 0, rescaled: -0.5, next: next.clone(), terminal: false },
        Transition { state: vec![0.0, 0.0], action: 1, rescaled: -0.5, next: next.clone(), terminal: true },
        Transition { state: vec![0.0, 0.0], action: 2, rescaled: -20.0, next: next.clone(), terminal: false },
        Transition { state: vec![0.0, 0.0], action: 2, rescaled: 0.5, next: next.clone(), terminal: true },
    ];
    let t = algorithm::targets(&q, &batch, 1.0, 0.0, 10.0).unwrap();
    assert!((t[0] - (-0.5 + best).clamp(-10.0, 0.0)).abs() < 1e-6, "{t:?} vs best next {best}");
    assert_eq!(t[1], -0.5, "terminal: no future");
    assert_eq!(t[2], -10.0, "clamped to -max_cost");
    assert_eq!(t[3], 0.0, "clamped to 0: no return is positive");
    let t_disc = algorithm::targets(&q, &batch[..1], 0.5, 0.0, 10.0).unwrap();
    assert!((t_disc[0] - (-0.5 + 0.5 * best).clamp(-10.0, 0.0)).abs() < 1e-6);
}

/// Advantage learning takes alpha times the taken action's gap to its state's best action off
/// the target: nothing for the best action, alpha times the gap for the others.
#[test]
fn advantage_learning_widens_the_gap_to_the_best_action() {
    let q = QNet::new(2, 8, 2, 3, 10.0, 1).unwrap();
    let (state, next) = (vec![0.3f32, 0.9], vec![0.5f32, -0.25]);
    let here = q.q_values(&state, 2).unwrap();
    let best_here = algorithm::argmax(&here);
    let gaps: Vec<f64> = here.iter().map(|&v| (here[best_here] - v) as f64).collect();
    assert!(gaps.iter().any(|&g| g > 1e-4), "an untrained network with equal Q-values: {here:?}");
    let batch: Vec<Transition> = (0..3)
        .map(|action| Transition { state: state.clone(), action, rescaled: -30.0, next: next.clone(), terminal: false })
        .collect();
    // A cost far from both clamps, so the targets show the gap whole.
    let plain = algorithm::targets(&q, &batch, 0.9, 0.0, 100.0).unwrap();
    let widened = algorithm::targets(&q, &batch, 0.9, 0.5, 100.0).unwrap();
    assert!(widened.iter().all(|&t| t > -100.0 && t < 0.0), "clamped: {widened:?}");
    for a in 0..3 {
        assert!(
            (plain[a] - widened[a] - 0.5 * gaps[a]).abs() < 1e-6,
            "action {a}: {plain:?} vs {widened:?}, gaps {gaps:?}"
        );
    }
    assert_eq!(plain[best_here], widened[best_here], "the best action's target moved");
}

#[test]
fn fit_reduces_the_error_on_the_taken_actions_only() {
    let mut q = QNet::new(2, 16, 2, 3, 1.0, 2).unwrap();
    let batch: Vec<Transition> = (0..8)
        .map(|i| Transition {
            state: vec![i as f32 / 8.0, 1.0 - i as f32 / 8.0],
            action: i % 3,
            rescaled: 0.0,
            next: vec![0.0, 0.0],
            terminal: true,
        })
        .collect();
    let targets: Vec<f64> = (0..8).map(|i| -(i as f64) / 8.0).collect();
    let err = |q: &QNet| -> f64 {
        batch
            .iter()
            .zip(&targets)
            .map(|(t, y)| (q.q_values(&t.state, 2).unwrap()[t.action] as f64 - y).powi(2))
            .sum::<f64>()
    };
    let before = err(&q);
    let mut rprop = Rprop::new(&q.net, 0.01, STEP_MIN, 1.0);
    algorithm::fit(&mut q, &batch, &targets, 200, &mut rprop).unwrap();
    let after = err(&q);
    assert!(after < 0.05 * before && after < 0.01, "squared error {before} -> {after}");

    // Only the taken actions' outputs are fitted: with every transition on action 0, the
    // output weights and biases of actions 1 and 2 do not move (the hidden layers do).
    let mut q = QNet::new(2, 16, 2, 3, 1.0, 5).unwrap();
    let on0: Vec<Transition> = batch.iter().map(|t| Transition { action: 0, ..t.clone() }).collect();
    let out = |q: &QNet| -> (Vec<Vec<f32>>, Vec<f32>) {
        (q.net.weights[2].chunks(3).map(|r| r.to_vec()).collect(), q.net.biases[2].clone())
    };
    let hidden = |q: &QNet| q.net.weights[0].clone();
    let (w0, b0, h0) = (out(&q).0, out(&q).1, hidden(&q));
    let mut rprop = Rprop::new(&q.net, 0.01, STEP_MIN, 1.0);
    algorithm::fit(&mut q, &on0, &targets, 20, &mut rprop).unwrap();
    let (w1, b1) = out(&q);
    for r in 0..16 {
        assert_ne!(w0[r][0], w1[r][0], "action 0's weights are fitted");
        assert_eq!((w0[r][1], w0[r][2]), (w1[r][1], w1[r][2]), "actions 1, 2 were not taken");
    }
    assert_eq!((b0[1], b0[2]), (b1[1], b1[2]));
    assert_ne!(h0, hidden(&q));
}

/// A fit that goes on from the last fit's Rprop state continues where that fit stopped; a
/// restarted Rprop first moves every weight by its initial step, which undoes much of a
/// fitted network (why the tuned preset carries the step sizes, `rprop_warm_start`).
#[test]
fn a_warm_started_rprop_keeps_a_fitted_network_fitted() {
    let batch: Vec<Transition> = (0..40)
        .map(|i| {
            let x = i as f32 / 40.0;
            Transition {
                state: vec![x, (6.0 * x).sin()],
                action: i % 3,
                rescaled: 0.0,
                next: vec![0.0; 2],
                terminal: true,
            }
        })
        .collect();
    let targets: Vec<f64> = batch.iter().map(|t| -0.5 - 0.4 * t.state[1] as f64 * t.state[0] as f64).collect();
    let mut fitted = QNet::new(2, 32, 2, 3, 1.0, 4).unwrap();
    let mut rprop = Rprop::new(&fitted.net, 0.01, STEP_MIN, 1.0);
    let first = algorithm::fit(&mut fitted, &batch, &targets, 300, &mut rprop).unwrap();
    assert!(first < 2e-3, "the first fit reaches a loss of {first}");
    // One more Rprop epoch each way: the loss reported is the one before that epoch's step,
    // so two epochs show the first step's effect.
    let (mut warm, mut cold) = (QNet::new(2, 32, 2, 3, 1.0, 0).unwrap(), QNet::new(2, 32, 2, 3, 1.0, 0).unwrap());
    (warm.net, cold.net) = (fitted.net.clone(), fitted.net.clone());
    let after_warm = algorithm::fit(&mut warm, &batch, &targets, 2, &mut rprop).unwrap();
    let mut restarted = Rprop::new(&cold.net, 0.01, STEP_MIN, 1.0);
    let after_cold = algorithm::fit(&mut cold, &batch, &targets, 2, &mut restarted).unwrap();
    assert!(after_warm <= 1.05 * first, "warm: {first} -> {after_warm}");
    assert!(after_cold > 100.0 * first, "restarted: {first} -> {after_cold}");
}

#[test]
fn discrete_actions_cover_every_combination() {
    assert_eq!(Task::Pendulum.discrete_actions(), vec![vec![-1.0], vec![0.0], vec![1.0]]);
    let b = Task::BallInCup.discrete_actions();
    assert_eq!(b.len(), 9);
    assert_eq!(b[0], vec![-1.0, -1.0]);
    assert_eq!(b[5], vec![0.0, 1.0]);
    assert_eq!(Task::Pendulum.action_repeat(), 4);
    assert_eq!(Task::BallInCup.action_repeat(), 6);
}

#[test]
fn bad_nfq_settings_are_named() {
    let bad = NfqConfig { sources: vec!["pixels".into()], ..Default::default() };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("nfq.sources") && e.contains("pixels"), "{e}");
    let bad = NfqConfig { sources: vec!["random".into(), "random".into()], ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("listed twice"));
    let bad = NfqConfig { epsilon: 1.5, ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.epsilon"));
    let bad = NfqConfig { horizon: Some(2), action_repeat: Some(4), ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.horizon"));
    let bad = NfqConfig { cost: "pain".into(), ..Default::default() };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("nfq.cost") && e.contains("pain") && e.contains("goal"), "{e}");
    let bad = NfqConfig { goal_angle: 4.0, ..Default::default() };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("nfq.goal_angle") && e.contains("inside the state space"), "{e}");
    let bad = NfqConfig { input_scaling: "unit".into(), ..Default::default() };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("nfq.input_scaling") && e.contains("shared"), "{e}");
    let bad = NfqConfig { trials: 0, ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.trials"));
    let bad = NfqConfig { rprop_step0: 2.0, rprop_step_max: 1.0, ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.rprop_step0"));
    let bad = NfqConfig { rprop_step_min: 0.0, ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.rprop_step_min"));
    let bad = NfqConfig { rprop_step_min: 0.1, ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("step_min <= step0"));
    let bad = NfqConfig { preset: "literal".into(), ..Default::default() };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("nfq.preset") && e.contains("literal") && e.contains("paper"), "{e}");
    let bad = NfqConfig { random_starts: Some(1.5), ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.random_starts"));
    let bad = NfqConfig { advantage_learning: 1.0, ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.advantage_learning"));
    let bad = NfqConfig { episodes_per_epoch: Some(0), ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("nfq.episodes_per_epoch"));
    // A repeat alone is fine: the horizon comes from the task.
    let ok = NfqConfig { action_repeat: Some(2), ..Default::default() }.resolve(Task::Pendulum);
    ok.validate().unwrap();
    assert_eq!((ok.horizon, ok.action_repeat), (Some(100), Some(2)));
}

/// The environment's state is [s_p; s_v] with s_v = alpha (s_p(t) - s_p(t-1)) from frames one
/// control step apart, for any action repeat: checked against frames rendered by hand.
#[test]
fn the_control_state_is_position_and_alpha_times_the_last_step() {
    use pve::data::sim::Simulator;
    use pve::model::encoder::{Encoder, EncoderShape};
    use pve::stages::nfq::{TaskEnv, View};
    let enc = Encoder::new(
        EncoderShape { image_size: 16, state_dim: 3 },
        7,
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let phi = |frames: &[u8]| -> Vec<f32> {
        let n = frames.len() / (16 * 16 * 3);
        let px: Vec<f32> = frames.iter().map(|&p| p as f32 / 255.0).collect();
        let x = candle_core::Tensor::from_vec(px, (n, 16, 16, 3), &candle_core::Device::Cpu).unwrap();
        enc.forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let alpha = 10.0;
    let task = Task::Pendulum;
    for repeat in [1usize, 4] {
        let cfg = NfqConfig { action_repeat: Some(repeat), horizon: Some(8 * repeat), ..Default::default() };
        let mut sim = Simulator::with_camera(task, "front", 16, 1).unwrap();
        let stats = (vec![0.0; 6], vec![1.0; 6]);
        let mut env = TaskEnv::new(&mut sim, View::Encoder { enc: &enc, alpha }, &cfg, stats);
        let s0 = env.reset().unwrap();
        let o1 = env.step(2).unwrap(); // +1 torque
        let o2 = env.step(0).unwrap(); // -1 torque

        // The same by hand: every control step rendered.
        let mut by_hand = Simulator::with_camera(task, "front", 16, 1).unwrap();
        let (qpos, qvel) = task.control_start();
        by_hand.reset(&qpos, &qvel);
        let mut frames = Vec::new();
        by_hand.render_into(&mut frames).unwrap();
        for a in [[1.0], [-1.0]] {
            for _ in 0..repeat {
                by_hand.step(&a);
                by_hand.render_into(&mut frames).unwrap();
            }
        }
        let sp = phi(&frames); // one state per control step
        let at = |t: usize| &sp[t * 3..(t + 1) * 3];
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4);
        assert!(close(&s0[..3], at(0)) && s0[3..].iter().all(|&v| v == 0.0), "repeat {repeat}: start {s0:?}");
        for (o, t) in [(&o1, repeat), (&o2, 2 * repeat)] {
            let v: Vec<f32> = at(t).iter().zip(at(t - 1)).map(|(a, b)| alpha as f32 * (a - b)).collect();
            assert!(close(&o.state[..3], at(t)), "repeat {repeat}: s_p at step {t}");
            assert!(close(&o.state[3..], &v), "repeat {repeat}: s_v at step {t}: {:?} vs {v:?}", &o.state[3..]);
        }
        assert!(o1.reward > 0.0 && o1.rescaled == o1.reward - repeat as f64);
    }
}

/// The `two_frames` state is the true positions where an encoder's frames are taken and their
/// change since the frame before: [p(t); p(t) - p(t-1)], t-1 one control step back whatever
/// the action repeat; at the control start the change is 0, from a random start it is over
/// the one step taken with action 0 (as an encoder sees it). `two_frames_angle` is the same
/// with the pole's (cos, sin) change replaced by its angle's: [p(t); x(t) - x(t-1), θ(t) -
/// θ(t-1)]. Checked against a simulator stepped by hand.
#[test]
fn the_two_frames_state_is_true_positions_and_their_last_change() {
    use pve::data::sim::Simulator;
    use pve::stages::nfq::{TaskEnv, View};
    use rand::SeedableRng;
    let task = Task::Cartpole;
    // The positions (x, cos θ, sin θ) and the angle θ.
    let positions = |sim: &Simulator| -> (Vec<f32>, f32) {
        (task.targets(sim.qpos(), sim.qvel())[..3].iter().map(|&v| v as f32).collect(), sim.qpos()[1] as f32)
    };
    let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
    let actions = task.discrete_actions();
    for angles in [false, true] {
        let expect = |(now, a): &(Vec<f32>, f32), (before, b): &(Vec<f32>, f32)| -> Vec<f32> {
            let change: Vec<f32> = match angles {
                false => now.iter().zip(before).map(|(x, y)| x - y).collect(),
                true => vec![now[0] - before[0], a - b],
            };
            [now.clone(), change].concat()
        };
        let dim = if angles { 5 } else { 6 };
        for repeat in [1usize, 4] {
            let cfg = NfqConfig { action_repeat: Some(repeat), horizon: Some(8 * repeat), ..Default::default() };
            let mut sim = Simulator::headless(task).unwrap();
            let mut env = TaskEnv::new(&mut sim, View::TwoFrames { angles }, &cfg, (vec![0.0; dim], vec![1.0; dim]));
            let s0 = env.reset().unwrap();
            let o1 = env.step(actions.len() - 1).unwrap();
            let o2 = env.step(0).unwrap();

            let mut by_hand = Simulator::headless(task).unwrap();
            let (qpos, qvel) = task.control_start();
            by_hand.reset(&qpos, &qvel);
            let mut p = vec![positions(&by_hand)]; // one per control step
            for a in [actions.len() - 1, 0] {
                for _ in 0..repeat {
                    by_hand.step(&actions[a]);
                    p.push(positions(&by_hand));
                }
            }
            let what = format!("angles {angles}, repeat {repeat}");
            assert!(close(&s0, &expect(&p[0], &p[0])), "{what}: start {s0:?}");
            for (o, t) in [(&o1, repeat), (&o2, 2 * repeat)] {
                assert!(p[t].1 != p[t - 1].1, "the pole should move");
                assert!(close(&o.state, &expect(&p[t], &p[t - 1])), "{what}, step {t}: {:?}", o.state);
            }

            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let s = env.reset_random(&mut rng).unwrap();
            let (qpos, qvel) = task.random_start(&mut rand_chacha::ChaCha8Rng::seed_from_u64(3));
            by_hand.reset(&qpos, &qvel);
            let before = positions(&by_hand);
            by_hand.step(&vec![0.0; task.action_dim()]);
            assert!(close(&s, &expect(&positions(&by_hand), &before)), "{what}: random start {s:?}");
        }
    }
}

/// The angle turned between two frames is read from (cos, sin) pairs whatever the turn's
/// sign and across the ±π seam; targets that are not such a pair change by their difference.
#[test]
fn the_angle_change_is_the_signed_turn_between_two_frames() {
    use pve::stages::nfq::env::{angle_changes, changes};
    let names = ["x", "cos_theta", "sin_theta"];
    let names_of: Vec<String> = changes(&names).into_iter().map(|(n, ..)| n).collect();
    assert_eq!(names_of, ["x_change", "theta_change"]);
    let at = |x: f32, th: f64| [x, th.cos() as f32, th.sin() as f32];
    for (from, to) in [(0.1, 0.3), (0.3, 0.1), (3.1, -3.1), (-3.1, 3.1), (-1.0, 1.0)] {
        let turn = angle_changes(&names, &at(0.5, to), &at(0.25, from));
        let expected = (to - from + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
        assert!((turn[0] - 0.25).abs() < 1e-7 && (turn[1] as f64 - expected).abs() < 1e-5, "{from} -> {to}: {turn:?}");
    }
    // Ball in cup has no angle: every change is a difference.
    let ball = Task::BallInCup.target_names();
    assert_eq!(changes(&ball[..4]).iter().filter(|c| c.2).count(), 0);
    assert_eq!(changes(&ball[..4]).len(), 4);
}

/// With `previous_action`, every state is the plain state followed by the values of the action
/// held over the decision that led to it, zeros at a start (nothing, or the zero action, was
/// held before its frames), and the Q-network's input grows by the action's dimensions.
#[test]
fn the_previous_action_follows_the_state() {
    use pve::data::sim::Simulator;
    use pve::stages::nfq::{TaskEnv, View};
    use rand::SeedableRng;
    for task in [Task::Cartpole, Task::BallInCup] {
        let actions = task.discrete_actions();
        let d = task.target_names().len();
        let stats = || (vec![0.0; d], vec![1.0; d]);
        let plain_cfg = NfqConfig::default();
        let cfg = NfqConfig { previous_action: true, ..Default::default() };
        let (mut sim_a, mut sim_b) = (Simulator::headless(task).unwrap(), Simulator::headless(task).unwrap());
        let mut plain = TaskEnv::new(&mut sim_a, View::TrueState, &plain_cfg, stats());
        let mut with = TaskEnv::new(&mut sim_b, View::TrueState, &cfg, stats());
        assert_eq!(with.state_dim(), plain.state_dim() + task.action_dim(), "{task}");
        let zeros = vec![0.0f32; task.action_dim()];
        let joined = |s: &[f32], a: &[f32]| -> Vec<f32> { s.iter().chain(a).copied().collect() };
        assert_eq!(with.reset().unwrap(), joined(&plain.reset().unwrap(), &zeros), "{task}: control start");
        for a in [actions.len() - 1, 0, actions.len() / 2 + 1] {
            let held: Vec<f32> = actions[a].iter().map(|&v| v as f32).collect();
            assert!(held.iter().any(|&v| v != 0.0), "{task}: action {a} should push");
            let (p, w) = (plain.step(a).unwrap(), with.step(a).unwrap());
            assert_eq!(w.state, joined(&p.state, &held), "{task}: after action {a}");
            assert_eq!((w.reward, w.rescaled), (p.reward, p.rescaled));
        }
        let rng = || rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (p, w) = (plain.reset_random(&mut rng()).unwrap(), with.reset_random(&mut rng()).unwrap());
        assert_eq!(w, joined(&p, &zeros), "{task}: random start");
        let (p, w) = (plain.goal_state(&mut rng()).unwrap(), with.goal_state(&mut rng()).unwrap());
        assert_eq!(w, joined(&p, &zeros), "{task}: goal state");
    }
}

/// `cross_products` are s_p,i s_v,j - s_p,j s_v,i over the pairs i < j: for a point turning on a
/// circle of centre c and radius r, the pair's term less c's (linear in s_v) is r² times the
/// angular rate, whatever the angle.
#[test]
fn the_cross_products_give_the_rate_an_angle_turns_on_a_circle() {
    use pve::stages::nfq::env::cross_products;
    assert_eq!(
        cross_products(&[1.0, 2.0, 3.0, 5.0, 7.0, 11.0]),
        [1.0 * 7.0 - 2.0 * 5.0, 11.0 - 3.0 * 5.0, 2.0 * 11.0 - 3.0 * 7.0]
    );
    let (c, r, rate) = ([0.3f64, -0.2], 1.7f64, 0.9f64);
    for th in [-3.0f64, -1.0, 0.0, 0.5, 2.5] {
        let p = [c[0] + r * th.cos(), c[1] + r * th.sin()];
        let v = [-r * rate * th.sin(), r * rate * th.cos()];
        let term = cross_products(&[p[0] as f32, p[1] as f32, v[0] as f32, v[1] as f32])[0] as f64;
        let centre = c[0] * v[1] - c[1] * v[0];
        assert!(((term - centre) / (r * r) - rate).abs() < 1e-5, "angle {th}: {term}");
    }
}

/// With `cross_products`, a state of positions and one velocity per position (`two_frames`, an
/// encoder's) is followed by its cross products of the standardised values, and the
/// Q-network's input grows by k (k - 1) / 2; the true state, whose velocity is already the
/// angle's rate, is left as it is.
#[test]
fn the_cross_products_follow_a_position_velocity_state() {
    use pve::data::sim::Simulator;
    use pve::stages::nfq::env::cross_products;
    use pve::stages::nfq::{TaskEnv, View};
    let task = Task::Cartpole;
    let cfg = NfqConfig { cross_products: true, ..Default::default() };
    let stats = (vec![0.1f32, -0.2, 0.3, 0.0, 0.05, -0.05], vec![2.0f32, 0.5, 1.5, 0.25, 4.0, 1.0]);
    let (mut sim_a, mut sim_b) = (Simulator::headless(task).unwrap(), Simulator::headless(task).unwrap());
    let mut plain = TaskEnv::new(&mut sim_a, View::TwoFrames { angles: false }, &NfqConfig::default(), stats.clone());
    let mut with = TaskEnv::new(&mut sim_b, View::TwoFrames { angles: false }, &cfg, stats);
    assert_eq!((plain.state_dim(), with.state_dim()), (6, 9));
    let joined = |s: Vec<f32>| -> Vec<f32> { [s.clone(), cross_products(&s)].concat() };
    assert_eq!(with.reset().unwrap(), joined(plain.reset().unwrap()), "control start");
    for a in [2, 0, 2] {
        let (p, w) = (plain.step(a).unwrap(), with.step(a).unwrap());
        assert!(w.state[6..].iter().any(|&v| v != 0.0), "after action {a}: {:?}", w.state);
        assert_eq!(w.state, joined(p.state), "after action {a}");
    }
    let d = task.target_names().len();
    let mut sim = Simulator::headless(task).unwrap();
    let truth = TaskEnv::new(&mut sim, View::TrueState, &cfg, (vec![0.0; d], vec![1.0; d]));
    assert_eq!(truth.state_dim(), d, "the true state gains nothing");
}

#[test]
fn nfq_renders_as_the_training_collect_did() {
    use pve::stages::nfq::collect_supersample;
    let record = |v: serde_json::Value| serde_json::json!({ "data_collect": { "camera": "front", "supersample": v } });
    assert_eq!(collect_supersample(&serde_json::json!({ "data_collect": { "camera": "front" } })).unwrap(), 1);
    assert_eq!(collect_supersample(&record(serde_json::json!(4))).unwrap(), 4);
    for bad in [serde_json::json!("4"), serde_json::json!(0), serde_json::json!(2.5)] {
        assert!(collect_supersample(&record(bad.clone())).is_err(), "supersample {bad} was accepted");
    }
}

#[test]
fn the_optimal_reference_is_the_best_sequence_on_a_short_horizon() {
    use pve::data::task::Task;
    use pve::stages::nfq::optimal;
    // 4 decisions of 3 actions: 81 sequences, all of them replayed.
    let mut best = f64::MIN;
    for code in 0..81usize {
        let seq: Vec<usize> = (0..4).map(|d| code / 3usize.pow(d) % 3).collect();
        best = best.max(optimal::replay(Task::Pendulum, 4, &seq).unwrap());
    }
    let r = optimal::beam_search(Task::Pendulum, 4, 4, 81, 1e-9).unwrap();
    assert!((r.ret - best).abs() < 1e-9, "beam {} vs exhaustive {best}", r.ret);
    assert!((optimal::replay(Task::Pendulum, 4, &r.actions).unwrap() - r.ret).abs() < 1e-9);
    // A narrow beam finds no more than the best, and reports its budget.
    let narrow = optimal::beam_search(Task::Pendulum, 4, 4, 2, 0.05).unwrap();
    assert!(narrow.ret <= best + 1e-9 && narrow.budget().contains("width 2"));
}

#[test]
fn bench_nfq_and_dense_report_the_fit_throughput_and_its_ceiling() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pve"))
        .args(["bench", "nfq", "--transitions", "600", "--epochs", "2", "--rounds", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let rate: f64 = text.split("median ").nth(1).and_then(|t| t.split(' ').next()).unwrap().parse().unwrap();
    assert!(rate > 0.0 && text.contains("600 transitions x 2 epochs"), "{text}");
    // The tile's ceiling beside it: two rates, one thread and all.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pve"))
        .args(["bench", "dense", "--reps", "200", "--rounds", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let rate =
        |after: &str| -> f64 { text.split(after).nth(1).and_then(|t| t.split(' ').next()).unwrap().parse().unwrap() };
    assert!(rate("median ") > 0.0 && rate("thread, ") > 0.0 && text.contains("threads at once"), "{text}");
}

#[test]
fn the_goal_cost_is_zero_only_in_the_goal_region() {
    use pve::data::sim::Simulator;
    use pve::stages::nfq::{TaskEnv, View};
    let cfg = NfqConfig { cost: "goal".into(), goal_cost: 0.01, ..Default::default() }.resolve(Task::Pendulum);
    let mut sim = Simulator::headless(Task::Pendulum).unwrap();
    let mut env = TaskEnv::new(&mut sim, View::TrueState, &cfg, (vec![0.0; 3], vec![1.0; 3]));
    assert!((env.max_cost() - 100.0 * 0.01).abs() < 1e-12, "the clamp follows the cost");
    env.reset().unwrap();
    let hanging = env.step(1).unwrap(); // no torque: still hanging, 4 control steps outside the goal
    assert!((hanging.rescaled + 4.0 * 0.01).abs() < 1e-12, "{}", hanging.rescaled);
    assert!(hanging.reward < 0.1, "the task's own reward is still reported: {}", hanging.reward);
    env.sim.reset(&[0.0], &[0.0]); // balanced upright: in the goal region
    assert_eq!(env.step(1).unwrap().rescaled, 0.0);
    // The paper's reading: 1 - reward per control step.
    let paper = NfqConfig::default().resolve(Task::Pendulum);
    let mut sim = Simulator::headless(Task::Pendulum).unwrap();
    let mut env = TaskEnv::new(&mut sim, View::TrueState, &paper, (vec![0.0; 3], vec![1.0; 3]));
    env.reset().unwrap();
    let o = env.step(1).unwrap();
    assert!((o.rescaled - (o.reward - 4.0)).abs() < 1e-12);
}

/// A preset sets the defaults of its keys, keys given beside it win, and resolving records the
/// values used.
#[test]
fn presets_fill_their_keys_and_explicit_keys_win() {
    let paper: NfqConfig = toml::from_str("preset = \"paper\"").unwrap();
    let paper = paper.resolve(Task::Pendulum);
    assert_eq!(
        (paper.episodes_per_epoch, paper.random_starts, paper.discount, paper.horizon_terminal),
        (Some(1), Some(0.0), Some(1.0), Some(true))
    );
    assert_eq!((paper.learn_from_evaluation, paper.rprop_warm_start), (Some(false), Some(false)));
    let tuned: NfqConfig = toml::from_str("discount = 0.9").unwrap();
    let tuned = tuned.resolve(Task::Pendulum);
    assert_eq!(tuned.preset, "tuned");
    assert_eq!(
        (tuned.episodes_per_epoch, tuned.random_starts, tuned.discount, tuned.horizon_terminal),
        (Some(3), Some(1.0), Some(0.9), Some(false))
    );
    assert_eq!((tuned.learn_from_evaluation, tuned.rprop_warm_start), (Some(true), Some(true)));
    let e = toml::from_str::<NfqConfig>("dicount = 0.9").unwrap_err().to_string();
    assert!(e.contains("dicount"), "{e}");
}

/// Counts the episodes that start at the control start and at random states.
struct Counting {
    chain: Chain,
    resets: usize,
    random: usize,
}

impl Env for Counting {
    fn state_dim(&self) -> usize {
        self.chain.state_dim()
    }
    fn n_actions(&self) -> usize {
        3
    }
    fn horizon(&self) -> usize {
        self.chain.horizon
    }
    fn max_cost(&self) -> f64 {
        self.chain.max_cost()
    }
    fn reset(&mut self) -> anyhow::Result<Vec<f32>> {
        self.resets += 1;
        self.chain.reset()
    }
    fn reset_random(&mut self, rng: &mut rand_chacha::ChaCha8Rng) -> anyhow::Result<Vec<f32>> {
        self.random += 1;
        self.chain.reset_random(rng)
    }
    fn goal_state(&mut self, rng: &mut rand_chacha::ChaCha8Rng) -> anyhow::Result<Vec<f32>> {
        self.chain.goal_state(rng)
    }
    fn step(&mut self, action: usize) -> anyhow::Result<Outcome> {
        self.chain.step(action)
    }
}

/// `random_starts` is the fraction of exploration episodes from random states (evaluations
/// always start at the control start); `hints` adds one terminal zero-cost transition per
/// action per hint state; `learn_from_evaluation` adds each evaluation episode after its
/// epoch.
#[test]
fn random_starts_hints_and_evaluations_shape_the_batch() {
    let run_with = |random_starts: f64, hints: usize, learn_from_evaluation: bool| {
        let mut env = Counting { chain: Chain { n: 5, pos: 0, horizon: 6 }, resets: 0, random: 0 };
        let cfg = NfqConfig {
            epochs: 10,
            hidden: 8,
            episodes_per_epoch: Some(2),
            random_starts: Some(random_starts),
            hints,
            learn_from_evaluation: Some(learn_from_evaluation),
            ..Default::default()
        };
        let (_, curve) = algorithm::run_trial(&mut env, &cfg, 0, &mut |_| {}).unwrap();
        (env.resets, env.random, curve[0].transitions, curve[9].transitions)
    };
    let run = |random_starts: f64, hints: usize| {
        let (resets, random, first, _) = run_with(random_starts, hints, false);
        (resets, random, first)
    };
    assert_eq!(run_with(1.0, 0, false).3, 10 * 12);
    assert_eq!(run_with(1.0, 0, true).3, 10 * 12 + 9 * 6, "the 9 evaluations before the last epoch's fit");
    assert_eq!(run(0.0, 0), (30, 0, 12), "control starts only: 2 exploration + 1 evaluation per epoch");
    assert_eq!(run(1.0, 0), (10, 20, 12), "every exploration episode from a random state");
    let (resets, random, _) = run(0.5, 0);
    assert_eq!(resets + random, 30);
    assert!(random > 3 && random < 17, "about half of 20 from random states: {random}");
    assert_eq!(run(0.0, 4).2, 12 + 4 * 3, "4 hint states x 3 actions");
}

/// Random and goal-region starts are states of the task: the true state matches the simulator,
/// and goal states lie in the goal region nearly at rest.
#[test]
fn random_and_goal_states_are_observed_from_the_simulator() {
    use pve::data::sim::Simulator;
    use pve::stages::nfq::{TaskEnv, View};
    use rand::SeedableRng;
    let cfg = NfqConfig { goal_angle: 0.2, ..Default::default() }.resolve(Task::Pendulum);
    let mut sim = Simulator::headless(Task::Pendulum).unwrap();
    let mut env = TaskEnv::new(&mut sim, View::TrueState, &cfg, (vec![0.0; 3], vec![1.0; 3]));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut spread = 0.0f64;
    for _ in 0..20 {
        let s = env.reset_random(&mut rng).unwrap();
        let (q, v) = (env.sim.qpos()[0], env.sim.qvel()[0]);
        assert!((s[0] as f64 - q.cos()).abs() < 1e-6 && (s[1] as f64 - q.sin()).abs() < 1e-6);
        assert!((s[2] as f64 - v).abs() < 1e-5);
        spread = spread.max(v.abs());
        let g = env.goal_state(&mut rng).unwrap();
        assert!(Task::Pendulum.in_goal(env.sim.qpos(), 0.2), "goal state outside the goal region");
        assert!(g[0] as f64 >= 0.2f64.cos() && g[2].abs() < 0.2, "{g:?}");
    }
    assert!(spread > 1.0, "random starts should move: fastest {spread}");
}
