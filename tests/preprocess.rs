//! Preprocessing of a whole observation with the `tiny` package's own
//! statistics: joint normalisation, tokens, tactile features, image layout.

use tacsushi_model::text::InstructionTokenizer;
use tacsushi_model::{ImageData, ObservationRef};
use tacsushi_tests::package;

#[test]
fn prepare_normalises_joints_pads_tokens_and_computes_tactile_features() {
    let pkg = package("tiny");
    let m = pkg.manifest();
    let n = &m.normalization;
    // Joint k at mean + k * std normalises to k.
    let joints: Vec<f32> = (0..16).map(|k| n.joint_mean[k] + k as f32 * n.joint_std[k]).collect();
    // Taxel 0 of the current sample is (3, 4, 0) -> magnitude 5; an older sample has 10 there.
    let mut old = vec![0.0f32; 204];
    old[2] = 10.0;
    let mut now = vec![0.0f32; 204];
    now[0] = 3.0;
    now[1] = 4.0;
    let cam = &m.cameras[0];
    let rgb = vec![255u8; (cam.width * cam.height * 3) as usize];
    let images = [ImageData::Rgb8 { width: cam.width, height: cam.height, data: &rgb }];
    let samples: [&[f32]; 2] = [&old, &now];
    let p = pkg
        .prepare(ObservationRef { instruction: "Shape the rice ball".into(), joints: &joints, tactile: &samples, images: &images })
        .unwrap();

    for (k, v) in p.joints.iter().enumerate() {
        assert!((v - k as f32).abs() < 1e-4, "joint {k}: {v}");
    }
    assert_eq!(p.tokens.len(), m.tokenizer.max_tokens);
    let words = p.tokens.iter().take_while(|t| **t != m.tokenizer.pad_id).count();
    assert_eq!(words, 4, "four known words, then padding: {:?}", p.tokens);
    assert!(p.tokens[words..].iter().all(|t| *t == m.tokenizer.pad_id));
    assert!(p.tokens[..words].iter().all(|t| *t != 1), "no unknown words: {:?}", p.tokens);

    let s = m.tactile.scale;
    assert_eq!(p.tactile.len(), 3 * 68);
    assert!((p.tactile[0] - 5.0 * s).abs() < 1e-6, "magnitude now");
    assert!((p.tactile[68] - 10.0 * s).abs() < 1e-6, "causal peak");
    assert!((p.tactile[136] - 7.5 * s).abs() < 1e-6, "causal mean of 10 and 5");
    assert!(p.tactile[1..68].iter().all(|v| *v == 0.0));

    // White pixels normalise to (1 - mean) / std in every plane, [3, H, W].
    let plane = (cam.resize[0] * cam.resize[1]) as usize;
    assert_eq!(p.images[0].len(), 3 * plane);
    for c in 0..3 {
        let want = (1.0 - cam.mean[c]) / cam.std[c];
        assert!(p.images[0][c * plane..(c + 1) * plane].iter().all(|v| (v - want).abs() < 1e-4), "plane {c}");
    }
}

#[test]
fn unknown_words_map_to_unk_and_long_instructions_are_refused_unless_truncation_is_on() {
    let pkg = package("tiny");
    let ids = pkg.tokenizer().encode("zzzqx rice", "instruction").unwrap();
    assert_eq!(ids[0], 1, "[UNK] is id 1 in the reference tokenizer");
    let long = "rice ".repeat(40);
    let err = pkg.tokenizer().encode(&long, "instruction").unwrap_err();
    assert_eq!(err.field, "instruction");
    assert!(err.message.contains("40 tokens, the model takes at most 16"), "{err}");
    // Through `prepare`, as a Predict does.
    let m = pkg.manifest();
    let cam = &m.cameras[0];
    let rgb = vec![0u8; (cam.width * cam.height * 3) as usize];
    let images = [ImageData::Rgb8 { width: cam.width, height: cam.height, data: &rgb }];
    let joints = m.normalization.joint_mean.clone();
    let sample = vec![0.0f32; 204];
    let samples: [&[f32]; 1] = [&sample];
    let obs = ObservationRef { instruction: long.as_str().into(), joints: &joints, tactile: &samples, images: &images };
    assert_eq!(pkg.prepare(obs).unwrap_err(), err);

    let mut section = m.tokenizer.clone();
    assert!(!section.truncate, "truncation is off unless the manifest asks for it");
    section.truncate = true;
    let truncating = InstructionTokenizer::load(&pkg.file(&section.file), &section).unwrap();
    let ids = truncating.encode(&long, "instruction").unwrap();
    assert_eq!(ids.len(), 16);
    assert!(ids.iter().all(|t| *t == ids[0] && *t > 1), "truncated to L, no padding: {ids:?}");
}

/// The reference tokenizer has no post-processor, so the default
/// `add_special_tokens = true` gives the ids the generator's packages were made with.
#[test]
fn special_tokens_do_not_change_the_reference_tokenizer_ids() {
    let pkg = package("tiny");
    let section = &pkg.manifest().tokenizer;
    assert!(section.add_special_tokens, "the default follows Hugging Face");
    let mut without = section.clone();
    without.add_special_tokens = false;
    let without = InstructionTokenizer::load(&pkg.file(&section.file), &without).unwrap();
    for text in ["Shape the rice ball", "zzzqx rice", "place the fish on top, then press gently", "rice ".repeat(16).as_str()] {
        let a = pkg.tokenizer().encode(text, "instruction").unwrap();
        assert_eq!(a, without.encode(text, "instruction").unwrap(), "{text}");
    }
}

#[test]
fn denormalisation_uses_the_action_statistics() {
    let pkg = package("tiny");
    let n = &pkg.manifest().normalization;
    let mut a = vec![1.0f32; 16 * 13];
    pkg.denormalize_actions(&mut a, &[0.0; 16]).expect("one chunk, one observation's joints");
    for (i, v) in a.iter().enumerate() {
        let k = i % 13;
        assert!((v - (n.action_mean[k] + n.action_std[k])).abs() < 1e-6);
    }
}
