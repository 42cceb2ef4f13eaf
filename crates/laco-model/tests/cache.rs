//! The KV cache, decode steps, foreign KV injection, attention capture and positions.

mod common;

use common::{FIXTURES, bit_identical, expected, fixture, max_abs_diff, to_vec};
use laco_model::candle_core::{DType, Device, Tensor};
use laco_model::{Exec, ForeignKv, ForwardOptions, Input, KvCache, LayerKv, Model, ModelConfig};

fn opts() -> ForwardOptions<'static> {
    ForwardOptions::default()
}

fn last_logits(model: &Model, hidden: &Tensor) -> Tensor {
    let t = hidden.dims()[0];
    model.logits(&hidden.narrow(0, t - 1, 1).unwrap()).unwrap()
}

#[test]
fn decode_steps_equal_full_forward() {
    for name in FIXTURES {
        let model = Model::load(fixture(name)).unwrap();
        let tokens = expected(name).tokens;
        for exec in [Exec::Differentiable, Exec::Fused] {
            let o = ForwardOptions { exec, ..opts() };
            let mut full_cache = model.new_cache();
            let full = model.forward_tokens(&tokens, &mut full_cache, &o).unwrap();
            let full_logits = model.logits(&full.hidden).unwrap();

            // Prefill a prefix, then one token at a time.
            let mut cache = model.new_cache();
            model.forward_tokens(&tokens[..4], &mut cache, &o).unwrap();
            for (i, &tok) in tokens.iter().enumerate().skip(4) {
                let step = model.forward_tokens(&[tok], &mut cache, &o).unwrap();
                assert_eq!(step.positions, vec![i as u32]);
                let want = full_logits.narrow(0, i, 1).unwrap();
                let err = max_abs_diff(&model.logits(&step.hidden).unwrap(), &want);
                assert!(err < 1e-5, "{name} {exec:?} position {i}: {err}");
            }
            assert_eq!(cache.len(), tokens.len());
            assert_eq!(cache.positions(), full_cache.positions());
            assert_eq!(cache.next_position(), tokens.len() as u32);
            for l in 0..model.num_layers() {
                assert!(
                    max_abs_diff(&cache.layer(l).unwrap().k, &full_cache.layer(l).unwrap().k)
                        < 1e-5
                );
                assert!(
                    max_abs_diff(&cache.layer(l).unwrap().v, &full_cache.layer(l).unwrap().v)
                        < 1e-5
                );
            }

            // Chunked prefill (several positions per step) agrees too.
            let mut chunked = model.new_cache();
            model
                .forward_tokens(&tokens[..5], &mut chunked, &o)
                .unwrap();
            let rest = model
                .forward_tokens(&tokens[5..], &mut chunked, &o)
                .unwrap();
            let err = max_abs_diff(
                &model.logits(&rest.hidden).unwrap(),
                &full_logits.narrow(0, 5, tokens.len() - 5).unwrap(),
            );
            assert!(err < 1e-5, "{name} {exec:?} chunked: {err}");
        }
    }
}

#[test]
fn fused_and_differentiable_paths_agree() {
    for name in FIXTURES {
        let model = Model::load(fixture(name)).unwrap();
        let tokens = expected(name).tokens;
        let run = |exec| {
            let mut c = model.new_cache();
            let o = ForwardOptions {
                exec,
                capture_attention: true,
                ..opts()
            };
            (model.forward_tokens(&tokens, &mut c, &o).unwrap(), c)
        };
        let (a, ca) = run(Exec::Differentiable);
        let (b, cb) = run(Exec::Fused);
        assert!(max_abs_diff(&a.hidden, &b.hidden) < 1e-5);
        for l in 0..model.num_layers() {
            assert!(max_abs_diff(&ca.layer(l).unwrap().k, &cb.layer(l).unwrap().k) < 1e-5);
            let (pa, pb) = (
                &a.attention.as_ref().unwrap().per_layer[l],
                &b.attention.as_ref().unwrap().per_layer[l],
            );
            assert!(max_abs_diff(pa, pb) < 1e-5);
        }
    }
}

#[test]
fn mixed_token_and_embedding_inputs() {
    let model = Model::load(fixture("llama-tiny")).unwrap();
    let tokens = expected("llama-tiny").tokens;
    let mut c1 = model.new_cache();
    let all = model.forward_tokens(&tokens, &mut c1, &opts()).unwrap();
    // Observation-like embeddings in the middle of token ids.
    let mid = model.embed_tokens(&tokens[3..8]).unwrap();
    let mut c2 = model.new_cache();
    let mixed = model
        .forward(
            &[
                Input::Tokens(&tokens[..3]),
                Input::Embeds(&mid),
                Input::Tokens(&tokens[8..]),
            ],
            &mut c2,
            &opts(),
        )
        .unwrap();
    assert!(bit_identical(&all.hidden, &mixed.hidden));
    // A latent step: the last hidden state fed back as an input embedding.
    let h = all.hidden.narrow(0, tokens.len() - 1, 1).unwrap();
    let latent = model.forward_embeds(&h, &mut c1, &opts()).unwrap();
    assert_eq!(latent.positions, vec![tokens.len() as u32]);
    assert_eq!(c1.len(), tokens.len() + 1);
    assert_eq!(latent.hidden.dims(), &[1, 32]);
}

#[test]
fn attention_capture_is_the_softmax_actually_used() {
    let model = Model::load(fixture("qwen2-tiny")).unwrap();
    let tokens = expected("qwen2-tiny").tokens;
    let mut cache = model.new_cache();
    let o = ForwardOptions {
        capture_attention: true,
        ..opts()
    };
    model.forward_tokens(&tokens[..7], &mut cache, &o).unwrap();
    let step = model.forward_tokens(&tokens[7..], &mut cache, &o).unwrap();
    let maps = step.attention.unwrap();
    assert_eq!(maps.ego_keys, tokens.len());
    assert_eq!(maps.foreign_keys, vec![0, 0]);
    let cfg = model.config();
    let t = tokens.len() - 7;
    for (l, p) in maps.per_layer.iter().enumerate() {
        assert_eq!(p.dims(), &[cfg.num_attention_heads, t, tokens.len()]);
        assert_eq!(p.dtype(), DType::F32);
        let rows = p.sum(2).unwrap();
        assert!(max_abs_diff(&rows, &Tensor::ones_like(&rows).unwrap()) < 1e-5);
        // Causal: new query i sees cache entries 0 ..= 7 + i only.
        let v = p.to_vec3::<f32>().unwrap();
        for head in &v {
            for (i, row) in head.iter().enumerate() {
                for (j, &w) in row.iter().enumerate() {
                    if j > 7 + i {
                        assert_eq!(w, 0.0, "layer {l} query {i} key {j}");
                    } else {
                        assert!(w > 0.0);
                    }
                }
            }
        }
    }
    // The same queries in one full forward get the same weights (the cache changes nothing).
    let mut full_cache = model.new_cache();
    let full = model
        .forward_tokens(&tokens, &mut full_cache, &o)
        .unwrap()
        .attention
        .unwrap();
    for l in 0..model.num_layers() {
        let rows = full.per_layer[l].narrow(1, 7, t).unwrap();
        assert!(max_abs_diff(&rows, &maps.per_layer[l]) < 1e-5);
    }
}

fn sender_payload(model: &Model, tokens: &[u32], layers: std::ops::Range<usize>) -> KvCache {
    let mut c = model.new_cache();
    model.forward_tokens(tokens, &mut c, &opts()).unwrap();
    c.layer_range(layers).unwrap()
}

#[test]
fn empty_foreign_changes_nothing() {
    for name in FIXTURES {
        let model = Model::load(fixture(name)).unwrap();
        let tokens = expected(name).tokens;
        let cfg = model.config().clone();
        let zero = Tensor::zeros(
            (cfg.num_key_value_heads, 0, cfg.head_dim),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let zero_kv = LayerKv::new(zero.clone(), zero).unwrap();
        let empty_payload = sender_payload(&model, &tokens, 0..1)
            .select_tokens(&[])
            .unwrap();
        assert!(empty_payload.is_empty());
        let variants = [
            ForeignKv::none(),
            ForeignKv::from_cache(&empty_payload),
            ForeignKv::from_cache(&KvCache::new(0, cfg.num_hidden_layers)),
            ForeignKv {
                per_layer: vec![Some(zero_kv.clone()), None, Some(zero_kv)],
            },
        ];
        for exec in [Exec::Differentiable, Exec::Fused] {
            let run = |foreign: Option<&ForeignKv>| {
                let o = ForwardOptions {
                    foreign,
                    exec,
                    capture_attention: true,
                    capture_layer_outputs: true,
                };
                let mut c = model.new_cache();
                let a = model.forward_tokens(&tokens[..6], &mut c, &o).unwrap();
                let b = model.forward_tokens(&tokens[6..7], &mut c, &o).unwrap();
                (a, b, c)
            };
            let (a0, b0, c0) = run(None);
            for f in &variants {
                assert!(f.is_empty());
                let (a, b, c) = run(Some(f));
                for (x, y) in [(&a0, &a), (&b0, &b)] {
                    assert!(bit_identical(&x.hidden, &y.hidden), "{name}");
                    let (xa, ya) = (x.attention.as_ref().unwrap(), y.attention.as_ref().unwrap());
                    assert_eq!(xa.foreign_keys, ya.foreign_keys);
                    for l in 0..model.num_layers() {
                        assert!(bit_identical(&xa.per_layer[l], &ya.per_layer[l]));
                        assert!(bit_identical(
                            &x.layer_outputs.as_ref().unwrap()[l],
                            &y.layer_outputs.as_ref().unwrap()[l]
                        ));
                    }
                }
                for l in 0..model.num_layers() {
                    assert!(bit_identical(
                        &c0.layer(l).unwrap().k,
                        &c.layer(l).unwrap().k
                    ));
                    assert!(bit_identical(
                        &c0.layer(l).unwrap().v,
                        &c.layer(l).unwrap().v
                    ));
                }
            }
        }
    }
}

/// A 4-layer random model so that "layers below l" and "layers from l on" both have several members.
fn deep_model() -> Model {
    let mut cfg = ModelConfig::qwen2(64, 32, 48, 4, 4, 2);
    cfg.tie_word_embeddings = false;
    Model::new_trainable(cfg, 11).unwrap().0
}

#[test]
fn foreign_at_layer_l_leaves_shallower_layers_untouched() {
    let models = [
        Model::load(fixture("llama-tiny")).unwrap(),
        Model::load(fixture("qwen2-tiny")).unwrap(),
        deep_model(),
    ];
    let ego_tokens = [3u32, 14, 15, 9, 26, 5];
    let sender_tokens = [2u32, 7, 18, 28, 18, 28, 45];
    for model in &models {
        let n = model.num_layers();
        let payload = sender_payload(model, &sender_tokens, 0..n);
        for l in 0..n {
            // Inject at layer l only.
            let mut foreign = ForeignKv {
                per_layer: vec![None; n],
            };
            foreign.per_layer[l] = payload.layer(l).cloned();
            for exec in [Exec::Differentiable, Exec::Fused] {
                let run = |f: Option<&ForeignKv>| {
                    let o = ForwardOptions {
                        foreign: f,
                        exec,
                        capture_layer_outputs: true,
                        capture_attention: true,
                    };
                    let mut c = model.new_cache();
                    let prefill = model.forward_tokens(&ego_tokens, &mut c, &o).unwrap();
                    let step = model.forward_tokens(&[33], &mut c, &o).unwrap();
                    (prefill, step, c)
                };
                let (p0, s0, c0) = run(None);
                let (p1, s1, c1) = run(Some(&foreign));
                assert_eq!(
                    c1.len(),
                    ego_tokens.len() + 1,
                    "foreign tokens are not cached"
                );
                for (x, y) in [(&p0, &p1), (&s0, &s1)] {
                    let (xo, yo) = (
                        x.layer_outputs.as_ref().unwrap(),
                        y.layer_outputs.as_ref().unwrap(),
                    );
                    for k in 0..n {
                        if k < l {
                            assert!(bit_identical(&xo[k], &yo[k]), "layer {k} < {l} changed");
                        } else {
                            assert!(
                                max_abs_diff(&xo[k], &yo[k]) > 0.0,
                                "layer {k} >= {l} unchanged"
                            );
                        }
                    }
                    assert!(max_abs_diff(&x.hidden, &y.hidden) > 0.0);
                    let ya = y.attention.as_ref().unwrap();
                    let want: Vec<usize> = (0..n)
                        .map(|k| if k == l { sender_tokens.len() } else { 0 })
                        .collect();
                    assert_eq!(ya.foreign_keys, want);
                    // Foreign columns are fully visible to every ego query.
                    let cols = ya.per_layer[l]
                        .narrow(2, ya.ego_keys, sender_tokens.len())
                        .unwrap();
                    assert!(to_vec(&cols).iter().all(|&w| w > 0.0));
                }
                for k in 0..l {
                    assert!(bit_identical(
                        &c0.layer(k).unwrap().k,
                        &c1.layer(k).unwrap().k
                    ));
                    assert!(bit_identical(
                        &c0.layer(k).unwrap().v,
                        &c1.layer(k).unwrap().v
                    ));
                }
            }
        }
    }
}

#[test]
fn foreign_prefix_at_every_layer_equals_own_prefix() {
    // Foreign keys keep their rotary phase and are fully visible: a receiver whose queries
    // start where the sender's sequence ended, with the sender's cache injected at every
    // layer, computes what it would have computed had it processed that prefix itself.
    for name in FIXTURES {
        let model = Model::load(fixture(name)).unwrap();
        let tokens = expected(name).tokens;
        let (prefix, rest) = tokens.split_at(7);
        let mut own = model.new_cache();
        model.forward_tokens(prefix, &mut own, &opts()).unwrap();
        let want = model.forward_tokens(rest, &mut own, &opts()).unwrap();

        let payload = sender_payload(&model, prefix, 0..model.num_layers());
        let foreign = ForeignKv::from_cache(&payload);
        let mut ego = model.new_cache();
        ego.set_next_position(payload.next_position());
        let o = ForwardOptions {
            foreign: Some(&foreign),
            ..opts()
        };
        let got = model.forward_tokens(rest, &mut ego, &o).unwrap();
        assert_eq!(got.positions, want.positions);
        let err = max_abs_diff(&got.hidden, &want.hidden);
        assert!(err < 1e-5, "{name}: {err}");
    }
}

#[test]
fn reposition_equals_computing_at_the_new_positions() {
    for name in FIXTURES {
        let model = Model::load(fixture(name)).unwrap();
        let tokens = expected(name).tokens;
        let mut at0 = model.new_cache();
        let h0 = model
            .forward_tokens(&tokens, &mut at0, &opts())
            .unwrap()
            .hidden;
        let mut at9 = model.new_cache();
        at9.set_next_position(9);
        let h9 = model
            .forward_tokens(&tokens, &mut at9, &opts())
            .unwrap()
            .hidden;
        assert_eq!(at9.positions()[0], 9);
        // RoPE is relative: shifting the whole sequence changes no hidden state...
        assert!(max_abs_diff(&h0, &h9) < 1e-4, "{name}");
        // ...and re-rotating the keys computed at 0.. gives the keys computed at 9..
        let moved = model.reposition(&at0, at9.positions()).unwrap();
        assert_eq!(moved.positions(), at9.positions());
        assert_eq!(moved.next_position(), at9.next_position());
        for l in 0..model.num_layers() {
            assert!(max_abs_diff(&moved.layer(l).unwrap().k, &at9.layer(l).unwrap().k) < 1e-4);
            assert!(bit_identical(
                &moved.layer(l).unwrap().v,
                &at0.layer(l).unwrap().v
            ));
        }
        // And back.
        let back = model.reposition(&moved, at0.positions()).unwrap();
        for l in 0..model.num_layers() {
            assert!(max_abs_diff(&back.layer(l).unwrap().k, &at0.layer(l).unwrap().k) < 1e-5);
        }
        assert!(model.reposition(&at0, &[1, 2]).is_err());
    }
}

#[test]
fn cache_slicing_and_joining() {
    let model = Model::load(fixture("llama-tiny")).unwrap();
    let tokens = expected("llama-tiny").tokens;
    let mut cache = model.new_cache();
    let o = ForwardOptions {
        capture_attention: true,
        ..opts()
    };
    model.forward_tokens(&tokens[..8], &mut cache, &o).unwrap();
    let prefill_len = cache.len();
    // Two latent steps (ILD), hidden fed back.
    let mut h = model
        .forward_tokens(&tokens[8..9], &mut cache, &o)
        .unwrap()
        .hidden;
    for _ in 0..2 {
        h = model.forward_embeds(&h, &mut cache, &o).unwrap().hidden;
    }
    assert_eq!(cache.len(), 11);
    assert_eq!(cache.positions(), (0..11).collect::<Vec<u32>>().as_slice());
    let (nkv, hd) = (model.config().num_key_value_heads, model.config().head_dim);
    assert_eq!(cache.layer(0).unwrap().k.dims(), &[nkv, 11, hd]);
    assert_eq!(cache.num_elements(), 2 * 2 * nkv * 11 * hd);
    assert_eq!(cache.size_bytes(), cache.num_elements() * 4);

    // CHSA: Top-K prefill tokens in original order, then the latent trace.
    let salient = cache.select_tokens(&[1, 4, 6]).unwrap();
    assert_eq!(salient.positions(), &[1, 4, 6]);
    assert_eq!(salient.next_position(), 11);
    let latent = cache.narrow_tokens(prefill_len, 3).unwrap();
    assert_eq!(latent.positions(), &[8, 9, 10]);
    let chsa = salient.concat(&latent).unwrap();
    assert_eq!(chsa.positions(), &[1, 4, 6, 8, 9, 10]);
    for l in 0..2 {
        let k = &cache.layer(l).unwrap().k;
        let want = Tensor::cat(
            &[
                k.narrow(1, 1, 1).unwrap(),
                k.narrow(1, 4, 1).unwrap(),
                k.narrow(1, 6, 1).unwrap(),
                k.narrow(1, 8, 3).unwrap(),
            ],
            1,
        )
        .unwrap();
        assert!(bit_identical(&chsa.layer(l).unwrap().k, &want));
    }
    // SSKD: only the first L_comm layers travel.
    let payload = chsa.layer_range(0..1).unwrap();
    assert_eq!(payload.layer_indices(), 0..1);
    assert!(payload.layer(1).is_none());
    let foreign = ForeignKv::from_cache(&payload);
    assert_eq!(foreign.tokens_at(0), 6);
    assert_eq!(foreign.tokens_at(1), 0);
    // Several collaborators: their tokens are joined per layer.
    let mut both = foreign.clone();
    both.merge(&ForeignKv::from_cache(&cache.layer_range(0..2).unwrap()))
        .unwrap();
    assert_eq!(both.tokens_at(0), 6 + 11);
    assert_eq!(both.tokens_at(1), 11);

    // Transmission in f16 and back.
    let f16 = payload.to_dtype(DType::F16).unwrap();
    assert_eq!(f16.size_bytes(), payload.size_bytes() / 2);
    let back = f16.to_dtype(DType::F32).unwrap();
    assert!(max_abs_diff(&back.layer(0).unwrap().k, &payload.layer(0).unwrap().k) < 1e-2);
    // A received f16 payload can be injected directly (converted to the model dtype).
    let mut ego = model.new_cache();
    let fo = ForeignKv::from_cache(&f16);
    let with = ForwardOptions {
        foreign: Some(&fo),
        ..opts()
    };
    model.forward_tokens(&tokens[..3], &mut ego, &with).unwrap();

    // Rebuild from parts (a decoded payload).
    let rebuilt = KvCache::from_layers(
        0,
        payload.layers().to_vec(),
        payload.positions().to_vec(),
        None,
    )
    .unwrap();
    assert_eq!(rebuilt.next_position(), 11);
    assert!(KvCache::from_layers(0, payload.layers().to_vec(), vec![1, 2], None).is_err());

    // Errors instead of panics.
    assert!(cache.select_tokens(&[11]).is_err());
    assert!(cache.narrow_tokens(10, 2).is_err());
    assert!(cache.layer_range(1..3).is_err());
    assert!(cache.layer_range(1..1).is_err());
    assert!(salient.concat(&payload).is_err());
    let mut wrong = payload.clone();
    assert!(
        model.forward_tokens(&[1], &mut wrong, &opts()).is_err(),
        "not an ego cache"
    );
    let f = ForeignKv {
        per_layer: vec![None, None, Some(cache.layer(0).unwrap().clone())],
    };
    let bad = ForwardOptions {
        foreign: Some(&f),
        ..opts()
    };
    assert!(
        model
            .forward_tokens(&[1], &mut model.new_cache(), &bad)
            .is_err(),
        "layer beyond the model"
    );
    let q = cache.layer(0).unwrap().k.narrow(0, 0, 1).unwrap();
    let f = ForeignKv {
        per_layer: vec![Some(LayerKv::new(q.clone(), q).unwrap())],
    };
    let bad = ForwardOptions {
        foreign: Some(&f),
        ..opts()
    };
    let before = cache.len();
    assert!(
        model.forward_tokens(&[1], &mut cache, &bad).is_err(),
        "wrong head count"
    );
    assert_eq!(cache.len(), before, "a failed step leaves the cache alone");
    assert!(
        LayerKv::new(
            Tensor::zeros((2, 3, 8), DType::F32, &Device::Cpu).unwrap(),
            Tensor::zeros((2, 4, 8), DType::F32, &Device::Cpu).unwrap()
        )
        .is_err()
    );
}

#[test]
fn greedy_decoding_from_a_cache_with_a_payload() {
    let model = Model::load(fixture("llama-tiny")).unwrap();
    let tokens = expected("llama-tiny").tokens;
    let payload = sender_payload(&model, &tokens[..6], 0..1);
    let foreign = ForeignKv::from_cache(&payload);
    let o = ForwardOptions {
        foreign: Some(&foreign),
        exec: Exec::Fused,
        ..opts()
    };
    let mut cache = model.new_cache();
    let a = model
        .generate_greedy_cached(&mut cache, &tokens[6..9], 5, None, &o)
        .unwrap();
    assert_eq!(a.len(), 5);
    assert_eq!(cache.len(), 3 + 4);
    // Same thing step by step.
    let mut c2 = model.new_cache();
    let mut h = model
        .forward_tokens(&tokens[6..9], &mut c2, &o)
        .unwrap()
        .hidden;
    for &tok in &a {
        let l = last_logits(&model, &h)
            .squeeze(0)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let best = l
            .iter()
            .enumerate()
            .fold((0, f32::MIN), |b, (i, &x)| if x > b.1 { (i, x) } else { b })
            .0;
        assert_eq!(best as u32, tok);
        h = model.forward_tokens(&[tok], &mut c2, &o).unwrap().hidden;
    }
    assert!(
        model
            .generate_greedy_cached(&mut cache, &[], 3, None, &o)
            .is_err()
    );
}
