//! The communication modes in the agent: SSKD, asymmetric fusion, W_a, the wire format
//! (round trips and a fuzz of the decoder), prefill reuse and payload sizes, on hand-built
//! tensors and on the shipped model with scenes from the simulator.

use std::sync::Arc;

use laco_agent::comm::codec::{self, ModelShape, Outgoing, Received};
use laco_agent::comm::CommAgent;
use laco_proto::{CommOptions, WireDType};
use laco_lab::dataset::{CollectConfig, rollout};
use laco_agent::laco::ild::ridge_map;
use laco_agent::laco::{fusion, sskd};
use laco_proto::CommMode;
use laco_proto::payload::PayloadHeader;
use laco_model::candle_core::{DType, Device, Tensor};
use laco_model::vla::Vla;
use laco_model::{Exec, ForwardOptions, KvCache, LayerKv};
use laco_sim::observation::Observation;
use laco_sim::sensors::RigSpec;
use nalgebra::DMatrix;

fn vla() -> Arc<Vla> {
    Arc::new(laco_model::vla::builtin().expect("the shipped model is compiled in"))
}

/// Both vehicles' observations of one tick of quick-suite route r00 (seed 0), tick 40.
fn two_views() -> (Observation, Observation) {
    let map = Arc::new(laco_sim::map::Map::default_map().unwrap());
    let suite = laco_sim::suite::Suite::load("quick", &map).unwrap();
    let entry = suite.routes.iter().find(|r| r.name == "r00").unwrap();
    let cfg = CollectConfig { seeds: vec![0], every: 40, noise_share: 0.0, max_ticks: 41, ..CollectConfig::default() };
    let mut got = None;
    rollout(map.clone(), entry, 0, &cfg, None, &mut |views| {
        if let (Some(a), Some(b)) = (views.iter().find(|v| v.vehicle == 0), views.iter().find(|v| v.vehicle == 1)) {
            got = Some((a.obs.clone(), b.obs.clone()));
        }
    })
    .unwrap();
    got.expect("both vehicles are recorded at tick 40")
}

fn agent(mode: CommMode, opts: CommOptions) -> CommAgent {
    CommAgent::new(vla(), RigSpec::front(), mode, opts).unwrap()
}

/// `[heads, t, dim]` filled with `base + k·0.001` (distinct per layer through `base`).
fn filled(heads: usize, t: usize, dim: usize, base: f32) -> Tensor {
    let v: Vec<f32> = (0..heads * t * dim).map(|k| base + k as f32 * 1e-3).collect();
    Tensor::from_vec(v, (heads, t, dim), &Device::Cpu).unwrap()
}

fn hand_cache(layers: usize, t: usize, first_pos: u32) -> KvCache {
    let l = (0..layers).map(|l| LayerKv::new(filled(2, t, 4, l as f32), filled(2, t, 4, -(l as f32))).unwrap()).collect();
    KvCache::from_layers(0, l, (first_pos..first_pos + t as u32).collect(), None).unwrap()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect()
}

#[test]
fn sskd_keeps_exactly_the_first_l_comm_layers() {
    let c = hand_cache(5, 3, 0);
    for l_comm in 1..=5 {
        let p = sskd::distill(&c, l_comm).unwrap();
        assert_eq!((p.first_layer(), p.num_layers()), (0, l_comm));
        for l in 0..l_comm {
            assert_eq!(bits(&p.layer(l).unwrap().k), bits(&c.layer(l).unwrap().k), "layer {l} K");
            assert_eq!(bits(&p.layer(l).unwrap().v), bits(&c.layer(l).unwrap().v), "layer {l} V");
        }
        assert!(p.layer(l_comm).is_none(), "nothing at or beyond L_comm");
        assert_eq!(p.positions(), c.positions());
    }
    assert!(sskd::distill(&c, 0).is_err() && sskd::distill(&c, 6).is_err());
    // The depth option: 10 % of 6 layers is one layer; of 32, four.
    assert_eq!((laco_proto::Depth::DEFAULT.layers_of(6), laco_proto::Depth::DEFAULT.layers_of(32)), (1, 4));
}

#[test]
fn w_a_equals_a_direct_solve_of_the_ridge_problem() {
    // 7 "vocabulary" rows, 3 dims, untied.
    let w_out = DMatrix::from_fn(7, 3, |r, c| ((r * 3 + c) as f64 * 0.7).sin() + 0.1 * c as f64);
    let w_in = DMatrix::from_fn(7, 3, |r, c| ((r * 5 + 2 * c) as f64 * 0.3).cos());
    let ridge = 0.05;
    let w = ridge_map(&w_out, &w_in, ridge).unwrap();
    // Direct: (AᵀA + λI)⁻¹ AᵀB with an explicit inverse.
    let direct = (w_out.transpose() * &w_out + DMatrix::identity(3, 3) * ridge).try_inverse().unwrap() * w_out.transpose() * &w_in;
    assert!((&w - &direct).abs().max() < 1e-12, "{w} vs {direct}");
    // And it satisfies the normal equations.
    let residual = (w_out.transpose() * &w_out + DMatrix::identity(3, 3) * ridge) * &w - w_out.transpose() * &w_in;
    assert!(residual.abs().max() < 1e-12);
}

#[test]
fn fusion_reaches_only_the_layers_below_l_comm_and_leaves_the_ego_cache_alone() {
    let (a, b) = two_views();
    let mut ego = agent(CommMode::Laco, CommOptions { sskd_depth: laco_proto::Depth::Layers(2), ..CommOptions::default() });
    let mut other = agent(CommMode::Laco, CommOptions { sskd: false, ..CommOptions::default() });
    let mut tb = other.prefill(&b).unwrap();
    let Some(Outgoing::Kv(p)) = other.outgoing(&mut tb).unwrap() else { panic!("laco sends KV") };
    assert_eq!(p.num_layers(), 6, "--no-sskd sends every layer");
    let mut ta = ego.prefill(&a).unwrap();
    let q = ta.prefix_len() as u32;
    let fused = fusion::fuse(&ego.vla().lm, std::slice::from_ref(&p), Some(ego.l_comm()), q).unwrap();
    let foreign = &fused.foreign;
    assert_eq!(ego.l_comm(), 2);
    for l in 0..6 {
        assert_eq!(foreign.tokens_at(l), if l < 2 { p.len() } else { 0 }, "layer {l}");
    }
    // The payload lies in one band after the ego's prefix, the query after it.
    assert_eq!(fused.positions, (q..q + p.len() as u32).collect::<Vec<_>>());
    assert_eq!(fused.query_pos, q + p.len() as u32);
    // Two senders of unequal length (the second's payload cut short, as from a shorter
    // prefix): one band, the first sender's tokens then the second's, none at a position
    // of the ego's prefix, all before the query.
    let short = p.narrow_tokens(0, 5).unwrap();
    let two = fusion::fuse(&ego.vla().lm, &[p.clone(), short], Some(ego.l_comm()), q).unwrap();
    assert_eq!(two.foreign.tokens_at(0), p.len() + 5);
    assert!(two.positions.windows(2).all(|w| w[0] < w[1]) && two.positions[0] == q);
    assert_eq!(two.query_pos, q + p.len() as u32 + 5);

    // A decision with the fused payload: layers ≥ L_comm attend to the ego's keys only.
    let pre = ego.vla().prefill_prefix(&laco_agent::features::frame(ego.layout(), &a, &RigSpec::front(), &Default::default()), &[]).unwrap();
    let (prefix, layout) = (pre.cache, pre.layout);
    let before: Vec<(Vec<u32>, Vec<u32>)> = prefix.layers().iter().map(|l| (bits(&l.k), bits(&l.v))).collect();
    let mut cache = prefix.clone();
    cache.set_next_position(fused.query_pos);
    let opts = ForwardOptions { exec: Exec::Fused, foreign: Some(foreign), capture_attention: true, ..Default::default() };
    let act = ego.vla().lm.embed_tokens(&[laco_model::vla::special::ACT]).unwrap();
    let out = ego.vla().lm.forward_embeds(&act, &mut cache, &opts).unwrap();
    let maps = out.attention.unwrap();
    assert_eq!(maps.ego_keys, layout.prefix + 1);
    assert_eq!(maps.foreign_keys, vec![p.len(), p.len(), 0, 0, 0, 0]);
    for (l, a) in maps.per_layer.iter().enumerate() {
        assert_eq!(a.dims()[2], maps.ego_keys + maps.foreign_keys[l], "layer {l} key count");
    }
    // The ego cache holds its own prefix bit for bit plus the query, nothing received.
    assert_eq!(cache.len(), layout.prefix + 1);
    for (l, (k, v)) in before.iter().enumerate() {
        let kv = cache.layer(l).unwrap();
        assert_eq!(&bits(&kv.k.narrow(1, 0, layout.prefix).unwrap()), k, "layer {l} K");
        assert_eq!(&bits(&kv.v.narrow(1, 0, layout.prefix).unwrap()), v, "layer {l} V");
    }
    // Nothing received: the decision is the ego's, bit for bit.
    let none = fusion::fuse(&ego.vla().lm, &[], Some(2), q).unwrap();
    assert!(none.foreign.is_empty() && none.query_pos == q);
    let m0 = ego.decide(&mut ta, &[]).unwrap();
    let m1 = ego.ego_decision(&mut ta).unwrap();
    assert_eq!(m0, m1);
}

#[test]
fn decisions_reuse_the_prefix_and_match_a_full_prefill() {
    let (a, b) = two_views();
    for mode in [CommMode::Noncollab, CommMode::Language, CommMode::Visual, CommMode::NaiveKv, CommMode::Laco] {
        let mut ego = agent(mode, CommOptions::default());
        let mut tick = ego.prefill(&a).unwrap();
        // The split prompt (prefix, then <act>) decides as one full prefill does.
        let frame = laco_agent::features::frame(ego.layout(), &a, &RigSpec::front(), &{
            let mut m = laco_agent::features::EgoMemory::default();
            m.update(&a);
            m
        });
        let inst = ego.vla().vocab().encode(laco_agent::text::instruction(a.command));
        let full = ego.vla().decide(&laco_model::vla::Prompt { frame: &frame, instruction: &inst, context: &[], visual: &[] }, None).unwrap();
        let split = ego.ego_decision(&mut tick).unwrap();
        assert!((full.v_des - split.v_des).abs() < 1e-4 && (full.acc - split.acc).abs() < 1e-4, "{mode}: {full:?} vs {split:?}");
        if mode == CommMode::Noncollab {
            assert!(ego.outgoing(&mut tick).unwrap().is_none());
            continue;
        }
        // A decision with a received payload runs on the same prefilled tick.
        let mut other = agent(mode, CommOptions::default());
        let mut tb = other.prefill(&b).unwrap();
        let out = other.outgoing(&mut tb).unwrap().unwrap();
        let received = roundtrip(&out, mode, WireDType::F32, ego.shape());
        let m = ego.decide(&mut tick, &[(1, received)]).unwrap();
        assert!(m.v_des.is_finite());
        assert_eq!(tick.prefix_len(), ego.prefill(&a).unwrap().prefix_len());
    }
}

/// Encodes `out` as vehicle 1 would and decodes it as the receiver does.
fn roundtrip(out: &Outgoing, mode: CommMode, dtype: WireDType, shape: &ModelShape) -> Received {
    let (mut h, len) = codec::header_for(out, mode, dtype, 1, 40, 7, [1.0, 2.0, 0.3]).unwrap();
    let mut body = vec![0u8; len];
    codec::encode(out, &h, &mut body).unwrap();
    h.seal(&body);
    assert_eq!(h.verify(&body), Ok(mode));
    codec::decode(&h, &body, mode, shape, &Device::Cpu).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    a.to_dtype(DType::F32).unwrap().sub(&b.to_dtype(DType::F32).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
}

#[test]
fn every_mode_round_trips_through_the_wire_format() {
    let (_, b) = two_views();
    for mode in [CommMode::Language, CommMode::Visual, CommMode::NaiveKv, CommMode::Laco] {
        let mut s = agent(mode, CommOptions::default());
        let mut t = s.prefill(&b).unwrap();
        let out = s.outgoing(&mut t).unwrap().unwrap();
        for dtype in [WireDType::F32, WireDType::F16] {
            let tol = if dtype == WireDType::F32 { 0.0 } else { 2e-2 };
            match (&out, roundtrip(&out, mode, dtype, s.shape())) {
                (Outgoing::Kv(c), Received::Kv(r)) => {
                    assert_eq!(r.positions(), c.positions());
                    assert_eq!(r.num_layers(), c.num_layers());
                    for l in 0..c.num_layers() {
                        let (x, y) = (c.layer(l).unwrap(), r.layer(l).unwrap());
                        assert!(max_diff(&x.k, &y.k) <= tol * max_diff(&x.k, &x.k.zeros_like().unwrap()).max(1.0));
                        assert!(max_diff(&x.v, &y.v) <= tol * max_diff(&x.v, &x.v.zeros_like().unwrap()).max(1.0));
                    }
                }
                (Outgoing::Visual(x), Received::Visual(y)) => assert!(max_diff(x, &y) <= tol * 10.0),
                (Outgoing::Text(x), Received::Text(y)) => {
                    assert_eq!(x, &y);
                    assert!(!x.is_empty(), "the sender reasons in words");
                }
                (o, r) => panic!("{mode}: sent {o:?}, got {r:?}"),
            }
        }
    }
}

#[test]
fn laco_payloads_follow_their_options_and_undercut_the_visual_payload() {
    let (_, b) = two_views();
    let size = |mode: CommMode, opts: CommOptions| {
        let dtype = opts.kv_dtype;
        let mut s = agent(mode, opts);
        let mut t = s.prefill(&b).unwrap();
        let out = s.outgoing(&mut t).unwrap().unwrap();
        let (h, len) = codec::header_for(&out, mode, dtype, 1, 0, 0, [0.0; 3]).unwrap();
        (h, len, t.prefix_len(), t.obs_range().len())
    };
    let d = CommOptions::default();
    let (h, laco, t, n_obs) = size(CommMode::Laco, d.clone());
    assert_eq!(n_obs, 44, "32 patches, 12 object tokens");
    let keep = (0.3 * n_obs as f64).ceil() as u32;
    assert_eq!((h.layers, h.tokens), (1, keep + 10), "1 layer (10 % of 6), ⌈ρ·N_obs⌉ observation tokens + m latent steps");
    let (hv, visual, _, _) = size(CommMode::Visual, d.clone());
    let (_, laco16, _, _) = size(CommMode::Laco, CommOptions { kv_dtype: WireDType::F16, ..d.clone() });
    let (_, visual16, _, _) = size(CommMode::Visual, CommOptions { kv_dtype: WireDType::F16, ..d.clone() });
    println!("payload bytes, shipped model: laco f32 {laco} f16 {laco16}; visual f32 {visual} f16 {visual16} ({} tokens)", hv.tokens);
    assert!(laco < visual && laco16 < visual16);
    let (h, _, _, _) = size(CommMode::Laco, CommOptions { chsa: false, ..d.clone() });
    assert_eq!(h.tokens as usize, t + 10, "--no-chsa: every prefill token");
    let (h, _, _, _) = size(CommMode::Laco, CommOptions { sskd: false, ..d.clone() });
    assert_eq!(h.layers, 6, "--no-sskd: every layer");
    let (h, _, _, _) = size(CommMode::Laco, CommOptions { ild: false, ..d.clone() });
    assert_eq!(h.tokens, keep, "--no-ild: no latent tokens");
    let (h, _, _, _) = size(CommMode::Laco, CommOptions { chsa_ratio: 1.0, latent_steps: 3, sskd_depth: laco_proto::Depth::Fraction(0.5), ..d.clone() });
    assert_eq!((h.layers, h.tokens as usize), (3, n_obs + 3), "ρ = 1: every observation token");
    let (h, naive, _, _) = size(CommMode::NaiveKv, d);
    assert_eq!((h.layers, h.tokens as usize), (6, t + 1 + 10), "naive: the whole cache (prefix, <act>, latent steps)");
    assert!(naive > visual);
}

#[test]
fn the_decoder_survives_100k_random_and_mutated_payloads() {
    let shape = ModelShape { layers: 4, kv_heads: 2, head_dim: 4, hidden: 8, vocab: 40, max_positions: 512 };
    let dev = Device::Cpu;
    // Valid seeds of every mode.
    let kv = Outgoing::Kv(hand_cache(3, 5, 10));
    let vis = Outgoing::Visual(Tensor::from_vec((0..6 * 8).map(|k| k as f32 * 0.1).collect::<Vec<f32>>(), (6, 8), &dev).unwrap());
    let text = Outgoing::Text(vec![13, 20, 39, 14]);
    let seeds: Vec<(CommMode, WireDType, Outgoing)> = vec![
        (CommMode::Laco, WireDType::F32, kv.clone()),
        (CommMode::NaiveKv, WireDType::F16, kv),
        (CommMode::Visual, WireDType::F32, vis.clone()),
        (CommMode::Visual, WireDType::F16, vis),
        (CommMode::Language, WireDType::F32, text),
    ];
    let sealed: Vec<(CommMode, PayloadHeader, Vec<u8>)> = seeds
        .iter()
        .map(|(m, d, o)| {
            let (mut h, len) = codec::header_for(o, *m, *d, 1, 3, 4, [0.0; 3]).unwrap();
            let mut body = vec![0u8; len];
            codec::encode(o, &h, &mut body).unwrap();
            h.seal(&body);
            (*m, h, body)
        })
        .collect();
    for (m, h, body) in &sealed {
        assert!(codec::decode(h, body, *m, &shape, &dev).is_ok(), "{m} seed decodes");
    }
    let mut rng = laco_common::rng::SplitMix64(0x1AC0);
    let (mut accepted, mut rejected) = (0usize, 0usize);
    for i in 0..100_000u64 {
        let (mode, mut h, mut body) = sealed[(i % sealed.len() as u64) as usize].clone();
        match rng.below(6) {
            // Random bytes of a random length.
            0 => body = (0..rng.below(400)).map(|_| rng.next_u64() as u8).collect(),
            // Flipped bytes.
            1 => {
                for _ in 0..1 + rng.below(4) {
                    if !body.is_empty() {
                        let at = rng.below(body.len() as u64) as usize;
                        body[at] ^= 1 << rng.below(8);
                    }
                }
            }
            // Truncated or extended.
            2 => {
                let n = rng.below(body.len() as u64 + 16) as usize;
                body.resize(n, rng.next_u64() as u8);
            }
            // A header field set to a random value.
            3 => match rng.below(8) {
                0 => h.layers = rng.below(8) as u16,
                1 => h.kv_heads = rng.below(5) as u16,
                2 => h.head_dim = rng.below(16) as u16,
                3 => h.tokens = rng.next_u64() as u32 % 64,
                4 => h.pos_base = rng.next_u64() as u32,
                5 => h.dtype = rng.below(6) as u16,
                6 => h.first_layer = rng.below(4) as u16,
                _ => h.mode = rng.below(7) as u16,
            },
            // Special values planted in float bodies.
            4 => {
                if body.len() >= 24 {
                    let at = 20 + rng.below((body.len() - 24) as u64) as usize & !3;
                    let v = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX][rng.below(4) as usize];
                    body[at..at + 4].copy_from_slice(&v.to_le_bytes());
                }
            }
            // Text ids out of the vocabulary.
            _ => {
                if body.len() >= 4 {
                    let at = (rng.below(body.len() as u64 / 4) * 4) as usize;
                    body[at..at + 4].copy_from_slice(&(rng.next_u64() as u32 % 80).to_le_bytes());
                }
            }
        }
        // Half the time re-seal, so the content checks (not only the checksum) are hit.
        if rng.below(2) == 0 {
            h.seal(&body);
        }
        let res = h.verify(&body).map_err(|e| e.to_string()).and_then(|_| codec::decode(&h, &body, mode, &shape, &dev).map_err(|e| e.to_string()));
        match res {
            Ok(r) => {
                accepted += 1;
                // Whatever is accepted is well formed for this model.
                match r {
                    Received::Kv(c) => {
                        assert!(c.num_layers() >= 1 && c.num_layers() <= shape.layers && c.first_layer() == 0);
                        let l = c.layer(0).unwrap();
                        assert_eq!((l.k.dims()[0], l.k.dims()[2]), (shape.kv_heads, shape.head_dim));
                        assert!(c.positions().windows(2).all(|w| w[0] < w[1]));
                        for l in c.layers() {
                            assert!(l.k.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|x| x.is_finite()));
                        }
                    }
                    Received::Visual(t) => {
                        assert_eq!(t.dims()[1], shape.hidden);
                        assert!(t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|x| x.is_finite()));
                    }
                    Received::Text(ids) => assert!(ids.iter().all(|&w| (13..40).contains(&(w as usize)))),
                }
            }
            Err(_) => rejected += 1,
        }
    }
    assert_eq!(accepted + rejected, 100_000);
    assert!(rejected > 50_000 && accepted > 1_000, "accepted {accepted}, rejected {rejected}");
}

#[test]
fn latent_steps_continue_the_ego_act_step_from_its_hidden_state() {
    let (_, b) = two_views();
    let m = 3;
    let mut s = agent(CommMode::NaiveKv, CommOptions { latent_steps: m, ..CommOptions::default() });
    let mut t = s.prefill(&b).unwrap();
    let Some(Outgoing::Kv(p)) = s.outgoing(&mut t).unwrap() else { panic!("naive-kv sends KV") };
    assert_eq!(p.len(), t.prefix_len() + 1 + m, "the prefill, <act> and the latent steps");

    // By hand: the same prefix, then `<act>` (whose hidden state the driving loss trains)
    // as h^(0), then m latent steps through W_a.
    let vla = s.vla();
    let mut mem = laco_agent::features::EgoMemory::default();
    mem.update(&b);
    let frame = laco_agent::features::frame(s.layout(), &b, &RigSpec::front(), &mem);
    let inst = vla.vocab().encode(laco_agent::text::instruction(b.command));
    let prompt = laco_model::vla::Prompt { frame: &frame, instruction: &inst, context: &[], visual: &[] };
    let mut cache = vla.lm.new_cache();
    let (out, layout) = vla.prefill(&prompt, &mut cache, &ForwardOptions::default()).unwrap();
    assert_eq!(layout.tail, t.prefix_len(), "<act> right after the prefix");
    let act = out.hidden.narrow(0, layout.tail, 1).unwrap();
    let realign = laco_agent::laco::ild::Realignment::compute(&vla.lm, laco_agent::laco::ild::DEFAULT_RIDGE).unwrap();
    laco_agent::laco::ild::latent_steps(&vla.lm, &realign, &mut cache, &act, m, false).unwrap();
    assert_eq!(cache.positions(), p.positions());
    for l in 0..p.num_layers() {
        let (x, y) = (cache.layer(l).unwrap(), p.layer(l).unwrap());
        assert!(max_diff(&x.k, &y.k) < 1e-4, "layer {l} K");
        assert!(max_diff(&x.v, &y.v) < 1e-4, "layer {l} V");
    }
}

#[test]
fn training_fuses_a_payload_as_run_time_does() {
    use laco_agent::features::{self, EgoMemory};
    use laco_model::vla::{Batch, CollabView, Motion, Sample, Task};
    let (a, b) = two_views();
    let model = vla();
    let view = |o: &Observation| {
        let mut m = EgoMemory::default();
        m.update(o);
        (features::frame(features::Layout::of(&model), o, &RigSpec::front(), &m), model.vocab().encode(laco_agent::text::instruction(o.command)))
    };
    let ((fa, ia), (fb, ib)) = (view(&a), view(&b));
    // Each vehicle receives the other's payload; both in one batch (unequal lengths pad).
    let samples = [
        Sample { frame: fa.clone(), instruction: ia.clone(), shared_motion: Some(Motion::default()), collab: Some(CollabView { sender: 1, frame: fb.clone(), instruction: ib.clone() }), ..Sample::default() },
        Sample { frame: fb, instruction: ib, shared_motion: Some(Motion::default()), collab: Some(CollabView { sender: 0, frame: fa, instruction: ia }), ..Sample::default() },
    ];
    for depth in [1, 2, 6] {
        let opts = CommOptions { sskd_depth: laco_proto::Depth::Layers(depth), ..CommOptions::default() };
        let run_time = |rx_obs: &Observation, tx_obs: &Observation| {
            let mut tx = agent(CommMode::Laco, opts.clone());
            let mut tt = tx.prefill(tx_obs).unwrap();
            let Some(Outgoing::Kv(p)) = tx.outgoing(&mut tt).unwrap() else { panic!("laco sends KV") };
            let mut rx = agent(CommMode::Laco, opts.clone());
            let mut tr = rx.prefill(rx_obs).unwrap();
            (rx.decide(&mut tr, &[(9, Received::Kv(p))]).unwrap(), rx.ego_decision(&mut tr).unwrap())
        };
        let payloads = |v: &Vla, s: &Sample, prefix: usize| laco_agent::comm::training_payload(v, s.collab.as_ref().unwrap(), &opts, prefix, false);
        let trained = model.batch_motions(&Batch { samples: samples.iter().collect(), task: Task::DriveWithPayload, labels: Default::default() }, &payloads).unwrap();
        for (k, (rx, tx)) in [(&a, &b), (&b, &a)].into_iter().enumerate() {
            let (fused, alone) = run_time(rx, tx);
            let (x, y, z) = (trained[k].targets(), fused.targets(), alone.targets());
            let diff = x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
            assert!(diff < 1e-3, "depth {depth}, vehicle {k}: training {x:?} vs run time {y:?}");
            let moved = y.iter().zip(&z).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
            assert!(moved > 1e-4, "depth {depth}, vehicle {k}: the payload changes the decision at all");
        }
    }
}

#[test]
fn a_latent_adapter_changes_what_is_sent_and_learns_from_the_receiver_not_how_it_drives_alone() {
    use laco_agent::features::{self, EgoMemory};
    use laco_model::vla::{Batch, CollabView, Motion, Sample, Task, LATENT_ADAPTER};
    let (a, b) = two_views();
    let plain = vla();
    let (adapted, varmap) = plain.with_latent_adapter().unwrap();
    let adapted = Arc::new(adapted);
    let opts = CommOptions::default();
    let send = |model: &Arc<Vla>| {
        let mut tx = CommAgent::new(model.clone(), RigSpec::front(), CommMode::Laco, opts.clone()).unwrap();
        let mut t = tx.prefill(&b).unwrap();
        let Some(Outgoing::Kv(p)) = tx.outgoing(&mut t).unwrap() else { panic!("laco sends KV") };
        let mut rx = CommAgent::new(model.clone(), RigSpec::front(), CommMode::Laco, opts.clone()).unwrap();
        let mut r = rx.prefill(&a).unwrap();
        let fused = rx.decide(&mut r, &[(1, Received::Kv(p.clone()))]).unwrap();
        (p, fused, rx.ego_decision(&mut r).unwrap())
    };
    // At the identity it sends what the plain model sends.
    let (p0, fused0, alone0) = send(&plain);
    let (p1, fused1, alone1) = send(&adapted);
    assert_eq!(alone1, alone0);
    let l = p0.num_layers() - 1;
    assert!(max_diff(&p1.layer(l).unwrap().k, &p0.layer(l).unwrap().k) < 1e-4);
    let gap = fused1.targets().iter().zip(fused0.targets()).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(gap < 1e-3, "identity adapter: {gap}");
    // The receiver's loss reaches the sender's adapter through the payload, only when asked.
    let view = |o: &Observation| {
        let mut m = EgoMemory::default();
        m.update(o);
        (features::frame(features::Layout::of(&adapted), o, &RigSpec::front(), &m), adapted.vocab().encode(laco_agent::text::instruction(o.command)))
    };
    let ((fa, ia), (fb, ib)) = (view(&a), view(&b));
    let sample = Sample { frame: fa, instruction: ia, shared_motion: Some(Motion { v_des: 1.0, ..Motion::default() }), collab: Some(CollabView { sender: 1, frame: fb, instruction: ib }), ..Sample::default() };
    let batch = Batch { samples: vec![&sample], task: Task::DriveWithPayload, labels: Default::default() };
    let var = varmap.data().lock().unwrap().get(LATENT_ADAPTER).unwrap().clone();
    for grad in [true, false] {
        let payloads = |v: &Vla, s: &Sample, prefix: usize| laco_agent::comm::training_payload(v, s.collab.as_ref().unwrap(), &opts, prefix, grad);
        let (loss, _) = adapted.batch_loss_with(&batch, &payloads).unwrap();
        let grads = loss.backward().unwrap();
        let norm = grads.get(var.as_tensor()).map(|g| g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
        if grad {
            assert!(norm.is_some_and(|n| n > 0.0 && n.is_finite()), "gradient of the adapter: {norm:?}");
        } else {
            assert!(norm.is_none_or(|n| n == 0.0), "a detached payload trains nothing: {norm:?}");
        }
    }
    // Moved off the identity, it changes the latent part of the payload but not the ego's decision.
    let d = var.as_tensor().dims()[0];
    let moved: Vec<f32> = (0..d * d).map(|k| if k % (d + 1) == 0 { 1.0 } else if k % 7 == 0 { 0.3 } else { 0.0 }).collect();
    var.set(&Tensor::from_vec(moved, (d, d), &Device::Cpu).unwrap()).unwrap();
    let (p2, _, alone2) = send(&adapted);
    assert_eq!(alone2, alone0, "ego-only driving never reads the adapter");
    assert!(max_diff(&p2.layer(0).unwrap().k, &p0.layer(0).unwrap().k) > 1e-3, "the latent steps' keys move");
}

#[test]
fn a_foreign_adapter_changes_how_payloads_are_read_and_learns_without_touching_driving_alone() {
    use laco_agent::features::{self, EgoMemory};
    use laco_model::vla::{Batch, CollabView, FOREIGN_ADAPTER, Motion, Sample, Task};
    let (a, b) = two_views();
    let plain = vla();
    let (adapted, varmap) = plain.with_foreign_adapter().unwrap();
    let adapted = Arc::new(adapted);
    let opts = CommOptions::default();
    let mut tx = CommAgent::new(plain.clone(), RigSpec::front(), CommMode::Laco, opts.clone()).unwrap();
    let mut t = tx.prefill(&b).unwrap();
    let Some(Outgoing::Kv(p)) = tx.outgoing(&mut t).unwrap() else { panic!("laco sends KV") };
    let read = |model: &Arc<Vla>| {
        let mut rx = CommAgent::new(model.clone(), RigSpec::front(), CommMode::Laco, opts.clone()).unwrap();
        let mut r = rx.prefill(&a).unwrap();
        let fused = rx.decide(&mut r, &[(1, Received::Kv(p.clone()))]).unwrap();
        (fused, rx.ego_decision(&mut r).unwrap())
    };
    let (fused0, alone0) = read(&plain);
    let (fused1, alone1) = read(&adapted);
    assert_eq!(alone1, alone0);
    let gap = |x: &Motion, y: &Motion| x.targets().iter().zip(y.targets()).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    assert!(gap(&fused1, &fused0) < 1e-4, "at the identity it reads as the plain model does");
    // The receiver's loss reaches the adapter through a detached payload.
    let view = |o: &Observation| {
        let mut m = EgoMemory::default();
        m.update(o);
        (features::frame(features::Layout::of(&adapted), o, &RigSpec::front(), &m), adapted.vocab().encode(laco_agent::text::instruction(o.command)))
    };
    let ((fa, ia), (fb, ib)) = (view(&a), view(&b));
    let sample = Sample { frame: fa, instruction: ia, shared_motion: Some(Motion { v_des: 1.0, ..Motion::default() }), collab: Some(CollabView { sender: 1, frame: fb, instruction: ib }), ..Sample::default() };
    let batch = Batch { samples: vec![&sample], task: Task::DriveWithPayload, labels: Default::default() };
    let var = varmap.data().lock().unwrap().get(FOREIGN_ADAPTER).unwrap().clone();
    let payloads = |v: &Vla, s: &Sample, prefix: usize| laco_agent::comm::training_payload(v, s.collab.as_ref().unwrap(), &opts, prefix, false);
    let (loss, _) = adapted.batch_loss_with(&batch, &payloads).unwrap();
    let g = loss.backward().unwrap().get(var.as_tensor()).map(|g| g.get(0).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
    assert!(g.is_some_and(|n| n > 0.0 && n.is_finite()), "gradient at the fused layer: {g:?}");
    // Scaled values change the fused decision, never the ego's.
    var.set(&(var.as_tensor() * 0.5).unwrap()).unwrap();
    let (fused2, alone2) = read(&adapted);
    assert_eq!(alone2, alone0, "ego-only driving never reads the adapter");
    assert!(gap(&fused2, &fused0) > 1e-4, "the adapter changes what the payload does");
}
