#!/usr/bin/env python3
"""Write tiny ONNX models with exactly the input/output names, shapes and dtypes of the public
exports gaussiangraph supports, plus tokenizer.json files for them. The weights are random
(seeded) but the graphs are not arbitrary: each computes something that depends on all of its
inputs, so the Rust pre/post-processing around them can be tested for shapes, determinism,
thresholds and NMS.

  sam2/encoder.onnx, sam2/decoder.onnx   samexporter's SAM 2 / 2.1 pair
      encoder: image f32 [1,3,1024,1024] -> high_res_feats_0 [1,32,256,256],
               high_res_feats_1 [1,64,128,128], image_embed [1,256,64,64]
      decoder: image_embed, high_res_feats_0, high_res_feats_1,
               point_coords f32 [B,N,2] (1024-frame pixels), point_labels f32 [B,N],
               mask_input f32 [B,1,256,256], has_mask_input f32 [B]
               -> masks f32 [B,3,256,256] (logits, clamped to +-32), iou_predictions f32 [B,3]
      The tiny decoder draws three nested discs (radii 24, 64, 160 px + the prompt's spread)
      around the mean of the prompt points, modulated by the image embedding.
  clip/visual.onnx, clip/textual.onnx, clip/tokenizer.json   OpenCLIP ViT-B/16 as Immich exports it
      visual:  image f32 [B,3,224,224] -> embedding f32 [B,512]
      textual: text i32 [B,77]         -> embedding f32 [B,512]
      tokenizer.json: byte-level BPE in CLIP's layout (</w> suffix, <|startoftext|>/<|endoftext|>)
  gdino/model.onnx, gdino/tokenizer.json   Grounding DINO as the HF-transformers ONNX export
      pixel_values f32 [B,3,H,W], input_ids i64 [B,T], token_type_ids i64 [B,T],
      attention_mask i64 [B,T], pixel_mask i64 [B,H,W]
      -> logits f32 [B,900,256] (-inf past the text), pred_boxes f32 [B,900,4] (cx,cy,w,h in 0..1)
      tokenizer.json: a small uncased WordPiece (BERT layout: [CLS] ... [SEP])

Usage: make_tiny_onnx.py --out DIR [--seed N]
"""
import argparse
import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17


def const(name, array):
    return numpy_helper.from_array(np.asarray(array), name=name)


def save(graph, path):
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    model.producer_name = "gaussiangraph make_tiny_onnx.py"
    onnx.checker.check_model(model)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".part"
    onnx.save(model, tmp)
    os.replace(tmp, path)


def sam2_encoder(rng):
    n = helper.make_node
    nodes = [
        n("AveragePool", ["image"], ["p4"], kernel_shape=[4, 4], strides=[4, 4]),
        n("Conv", ["p4", "w0"], ["high_res_feats_0"]),
        n("AveragePool", ["image"], ["p8"], kernel_shape=[8, 8], strides=[8, 8]),
        n("Conv", ["p8", "w1"], ["high_res_feats_1"]),
        n("AveragePool", ["image"], ["p16"], kernel_shape=[16, 16], strides=[16, 16]),
        n("Conv", ["p16", "w2"], ["c2"]),
        n("Tanh", ["c2"], ["image_embed"]),
    ]
    inits = [
        const("w0", rng.normal(0, 0.5, (32, 3, 1, 1)).astype(np.float32)),
        const("w1", rng.normal(0, 0.5, (64, 3, 1, 1)).astype(np.float32)),
        const("w2", rng.normal(0, 0.5, (256, 3, 1, 1)).astype(np.float32)),
    ]
    f = TensorProto.FLOAT
    g = helper.make_graph(
        nodes,
        "sam2_encoder_tiny",
        [helper.make_tensor_value_info("image", f, [1, 3, 1024, 1024])],
        [
            helper.make_tensor_value_info("high_res_feats_0", f, [1, 32, 256, 256]),
            helper.make_tensor_value_info("high_res_feats_1", f, [1, 64, 128, 128]),
            helper.make_tensor_value_info("image_embed", f, [1, 256, 64, 64]),
        ],
        inits,
    )
    return g


def sam2_decoder(rng):
    n = helper.make_node
    f = TensorProto.FLOAT
    grid = ((np.arange(256, dtype=np.float32) + 0.5) * 4.0)
    nodes = [
        # Prompt points with label >= 0 count; padding points (label -1) do not.
        n("Greater", ["point_labels", "neg_half"], ["valid_b"]),
        n("Cast", ["valid_b"], ["valid"], to=f),
        n("ReduceSum", ["valid", "ax1"], ["nvalid"], keepdims=1),
        n("Add", ["nvalid", "eps"], ["nvalid_e"]),
        n("Div", ["valid", "nvalid_e"], ["w"]),  # [B,N]
        n("Gather", ["point_coords", "i0"], ["px"], axis=2),  # [B,N]
        n("Gather", ["point_coords", "i1"], ["py"], axis=2),
        n("Mul", ["px", "w"], ["wpx"]),
        n("Mul", ["py", "w"], ["wpy"]),
        n("ReduceSum", ["wpx", "ax1"], ["cx"], keepdims=1),  # [B,1]
        n("ReduceSum", ["wpy", "ax1"], ["cy"], keepdims=1),
        n("Sub", ["px", "cx"], ["dx"]),
        n("Sub", ["py", "cy"], ["dy"]),
        n("Mul", ["dx", "dx"], ["dx2"]),
        n("Mul", ["dy", "dy"], ["dy2"]),
        n("Add", ["dx2", "dy2"], ["dd2"]),
        n("Sqrt", ["dd2"], ["dd"]),
        n("Mul", ["dd", "w"], ["wdd"]),
        n("ReduceSum", ["wdd", "ax1"], ["spread"], keepdims=1),  # [B,1]
        n("Add", ["spread", "base_r"], ["r"]),  # [B,3]
        n("Mul", ["r", "r"], ["r2"]),
        n("Unsqueeze", ["r2", "ax23"], ["r2u"]),  # [B,3,1,1]
        n("Unsqueeze", ["cx", "ax23"], ["cxu"]),  # [B,1,1,1]
        n("Unsqueeze", ["cy", "ax23"], ["cyu"]),
        n("Sub", ["gx", "cxu"], ["gdx"]),  # [B,1,1,256]
        n("Sub", ["gy", "cyu"], ["gdy"]),  # [B,1,256,1]
        n("Mul", ["gdx", "gdx"], ["gdx2"]),
        n("Mul", ["gdy", "gdy"], ["gdy2"]),
        n("Add", ["gdx2", "gdy2"], ["d2"]),  # [B,1,256,256]
        n("Div", ["d2", "r2u"], ["q"]),  # [B,3,256,256]
        n("Sub", ["one", "q"], ["oneq"]),
        n("Mul", ["oneq", "slope"], ["disc"]),
        # Image dependence: the embedding's channel mean, upsampled 4x.
        n("ReduceMean", ["image_embed"], ["emb_mean"], axes=[1], keepdims=1),  # [1,1,64,64]
        n("Resize", ["emb_mean", "", "scales4"], ["emb_up"], mode="linear"),  # [1,1,256,256]
        n("Mul", ["emb_up", "emb_gain"], ["emb_term"]),
        n("ReduceMean", ["high_res_feats_0"], ["h0m"], keepdims=0),
        n("ReduceMean", ["high_res_feats_1"], ["h1m"], keepdims=0),
        n("ReduceMean", ["mask_input"], ["mim"], keepdims=0),
        n("ReduceMean", ["has_mask_input"], ["hmm"], keepdims=0),
        n("Add", ["h0m", "h1m"], ["s1"]),
        n("Add", ["mim", "hmm"], ["s2"]),
        n("Add", ["s1", "s2"], ["s3"]),
        n("Mul", ["s3", "tiny"], ["s4"]),
        n("Add", ["disc", "emb_term"], ["l1"]),
        n("Add", ["l1", "s4"], ["l2"]),
        n("Clip", ["l2", "lo", "hi"], ["masks"]),
        # Predicted IoU: a fixed per-output prior nudged by where the prompt sits.
        n("Mul", ["cx", "iou_gain"], ["cxg"]),
        n("Add", ["cxg", "iou_bias"], ["iou_logit"]),  # [B,3]
        n("Sigmoid", ["iou_logit"], ["iou_predictions"]),
    ]
    inits = [
        const("neg_half", np.array(-0.5, np.float32)),
        const("eps", np.array(1e-6, np.float32)),
        const("ax1", np.array([1], np.int64)),
        const("ax23", np.array([2, 3], np.int64)),
        const("i0", np.array(0, np.int64)),
        const("i1", np.array(1, np.int64)),
        const("base_r", np.array([[24.0, 64.0, 160.0]], np.float32)),
        const("gx", grid.reshape(1, 1, 1, 256)),
        const("gy", grid.reshape(1, 1, 256, 1)),
        const("one", np.array(1.0, np.float32)),
        const("slope", np.array(64.0, np.float32)),
        const("scales4", np.array([1, 1, 4, 4], np.float32)),
        const("emb_gain", np.array(float(rng.uniform(0.5, 1.0)), np.float32)),
        const("tiny", np.array(1e-3, np.float32)),
        const("lo", np.array(-32.0, np.float32)),
        const("hi", np.array(32.0, np.float32)),
        const("iou_gain", np.array(1e-4, np.float32)),
        const("iou_bias", np.array([[1.2, 2.2, 1.8]], np.float32)),
    ]
    g = helper.make_graph(
        nodes,
        "sam2_decoder_tiny",
        [
            helper.make_tensor_value_info("image_embed", f, [1, 256, 64, 64]),
            helper.make_tensor_value_info("high_res_feats_0", f, [1, 32, 256, 256]),
            helper.make_tensor_value_info("high_res_feats_1", f, [1, 64, 128, 128]),
            helper.make_tensor_value_info("point_coords", f, ["num_labels", "num_points", 2]),
            helper.make_tensor_value_info("point_labels", f, ["num_labels", "num_points"]),
            helper.make_tensor_value_info("mask_input", f, ["num_labels", 1, 256, 256]),
            helper.make_tensor_value_info("has_mask_input", f, ["num_labels"]),
        ],
        [
            helper.make_tensor_value_info("masks", f, ["num_labels", 3, 256, 256]),
            helper.make_tensor_value_info("iou_predictions", f, ["num_labels", 3]),
        ],
        inits,
    )
    return g


def clip_visual(rng):
    n = helper.make_node
    f = TensorProto.FLOAT
    nodes = [
        n("AveragePool", ["image"], ["p"], kernel_shape=[28, 28], strides=[28, 28]),  # [B,3,8,8]
        n("Flatten", ["p"], ["flat"], axis=1),  # [B,192]
        n("MatMul", ["flat", "w"], ["embedding"]),
    ]
    inits = [const("w", rng.normal(0, 1.0, (192, 512)).astype(np.float32))]
    return helper.make_graph(
        nodes,
        "clip_visual_tiny",
        [helper.make_tensor_value_info("image", f, ["batch", 3, 224, 224])],
        [helper.make_tensor_value_info("embedding", f, ["batch", 512])],
        inits,
    )


def clip_textual(rng):
    n = helper.make_node
    f = TensorProto.FLOAT
    nodes = [
        n("Mod", ["text", "vocab"], ["tok"]),
        n("Gather", ["table", "tok"], ["emb"], axis=0),  # [B,77,512]
        n("ReduceMean", ["emb"], ["embedding"], axes=[1], keepdims=0),
    ]
    inits = [
        const("vocab", np.array(1024, np.int32)),
        const("table", rng.normal(0, 1.0, (1024, 512)).astype(np.float32)),
    ]
    return helper.make_graph(
        nodes,
        "clip_textual_tiny",
        [helper.make_tensor_value_info("text", TensorProto.INT32, ["batch", 77])],
        [helper.make_tensor_value_info("embedding", f, ["batch", 512])],
        inits,
    )


def gdino(rng):
    n = helper.make_node
    f = TensorProto.FLOAT
    i64 = TensorProto.INT64
    nodes = [
        # 900 queries = a 30x30 grid of cells over the (padded) image.
        n("Cast", ["pixel_mask"], ["pm_f"], to=f),
        n("Unsqueeze", ["pm_f", "ax1"], ["pm_u"]),  # [B,1,H,W]
        n("Mul", ["pixel_values", "pm_u"], ["pv"]),
        n("Resize", ["pv", "", "", "size30"], ["cells"], mode="linear"),  # [B,3,30,30]
        n("Conv", ["cells", "wq"], ["qf"]),  # [B,1,30,30]
        n("Reshape", ["qf", "shape_bq"], ["qscore"]),  # [B,900]
        n("Unsqueeze", ["qscore", "ax2"], ["qs_u"]),  # [B,900,1]
        n("Mod", ["input_ids", "vocab"], ["tok"]),
        n("Gather", ["tok_table", "tok"], ["tscore"], axis=0),  # [B,T]
        n("Unsqueeze", ["tscore", "ax1"], ["ts_u"]),  # [B,1,T]
        n("Add", ["qs_u", "ts_u"], ["raw"]),  # [B,900,T]
        n("Cast", ["token_type_ids"], ["tt_f"], to=f),
        n("ReduceMean", ["tt_f"], ["tt_m"], keepdims=0),
        n("Mul", ["tt_m", "tiny"], ["tt_t"]),
        n("Add", ["raw", "tt_t"], ["raw2"]),
        n("Cast", ["attention_mask"], ["am_b"], to=TensorProto.BOOL),
        n("Unsqueeze", ["am_b", "ax1"], ["am_u"]),  # [B,1,T]
        n("Where", ["am_u", "raw2", "neg_inf"], ["masked"]),
        # Pad the text axis to 256 with -inf, as the real export does.
        n("Shape", ["input_ids"], ["ids_shape"]),
        n("Gather", ["ids_shape", "i1"], ["t_len"]),  # [1]
        n("Sub", ["max_text", "t_len"], ["pad_t"]),
        n("Concat", ["zeros5", "pad_t"], ["pads"], axis=0),
        n("Pad", ["masked", "pads", "neg_inf"], ["logits"], mode="constant"),
        # Boxes: each cell's centre, a size from the cell's colour.
        n("Conv", ["cells", "wb"], ["bf"]),  # [B,2,30,30]
        n("Sigmoid", ["bf"], ["bs"]),
        n("Mul", ["bs", "size_gain"], ["wh"]),
        n("Reshape", ["wh", "shape_b2q"], ["wh_q"]),  # [B,2,900]
        n("Transpose", ["wh_q"], ["wh_t"], perm=[0, 2, 1]),  # [B,900,2]
        n("Shape", ["wh_t"], ["wh_shape"]),
        n("Expand", ["centres", "wh_shape"], ["c_b"]),
        n("Concat", ["c_b", "wh_t"], ["pred_boxes"], axis=2),
    ]
    cy, cx = np.meshgrid((np.arange(30) + 0.5) / 30, (np.arange(30) + 0.5) / 30, indexing="ij")
    centres = np.stack([cx.ravel(), cy.ravel()], axis=1).astype(np.float32)[None]
    inits = [
        const("ax1", np.array([1], np.int64)),
        const("ax2", np.array([2], np.int64)),
        const("i1", np.array([1], np.int64)),
        const("size30", np.array([0, 0, 30, 30], np.int64)[:0]),
        const("shape_bq", np.array([0, 900], np.int64)),
        const("shape_b2q", np.array([0, 2, 900], np.int64)),
        const("wq", rng.normal(0, 2.0, (1, 3, 1, 1)).astype(np.float32)),
        const("wb", rng.normal(0, 1.0, (2, 3, 1, 1)).astype(np.float32)),
        const("vocab", np.array(30522, np.int64)),
        const("tok_table", rng.normal(-1.0, 1.5, (30522,)).astype(np.float32)),
        const("tiny", np.array(1e-3, np.float32)),
        const("neg_inf", np.array(-np.inf, np.float32)),
        const("max_text", np.array([256], np.int64)),
        const("zeros5", np.zeros(5, np.int64)),
        const("size_gain", np.array(0.4, np.float32)),
        const("centres", centres),
    ]
    # Resize with `sizes` needs the full output shape; build it from the input's batch/channels.
    nodes[3:4] = [
        n("Shape", ["pv"], ["pv_shape"]),
        n("Slice", ["pv_shape", "s0", "s2"], ["bc"]),
        n("Concat", ["bc", "hw30"], ["size30_full"], axis=0),
        n("Resize", ["pv", "", "", "size30_full"], ["cells"], mode="linear"),
    ]
    inits = [i for i in inits if i.name != "size30"] + [
        const("s0", np.array([0], np.int64)),
        const("s2", np.array([2], np.int64)),
        const("hw30", np.array([30, 30], np.int64)),
    ]
    return helper.make_graph(
        nodes,
        "grounding_dino_tiny",
        [
            helper.make_tensor_value_info("pixel_values", f, ["batch", 3, "height", "width"]),
            helper.make_tensor_value_info("input_ids", i64, ["batch", "text"]),
            helper.make_tensor_value_info("token_type_ids", i64, ["batch", "text"]),
            helper.make_tensor_value_info("attention_mask", i64, ["batch", "text"]),
            helper.make_tensor_value_info("pixel_mask", i64, ["batch", "height", "width"]),
        ],
        [
            helper.make_tensor_value_info("logits", f, ["batch", 900, 256]),
            helper.make_tensor_value_info("pred_boxes", f, ["batch", 900, 4]),
        ],
        inits,
    )


def bytes_to_unicode():
    """GPT-2 / CLIP byte-level alphabet: every byte maps to a printable code point."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(
        range(ord("®"), ord("ÿ") + 1)
    )
    cs = bs[:]
    k = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + k)
            k += 1
    return {b: chr(c) for b, c in zip(bs, cs)}


def clip_tokenizer():
    alphabet = [bytes_to_unicode()[b] for b in range(256)]
    vocab = {}
    for ch in alphabet:
        vocab[ch] = len(vocab)
    for ch in alphabet:
        vocab[ch + "</w>"] = len(vocab)
    merges = []
    # A handful of merges so that BPE really merges (and a test can see it).
    for word in ["mug", "cup", "chair", "red", "the", "a"]:
        parts = list(word[:-1]) + [word[-1] + "</w>"]
        while len(parts) > 1:
            a, b = parts[0], parts[1]
            merged = a + b
            if merged not in vocab:
                vocab[merged] = len(vocab)
                merges.append(f"{a} {b}")
            parts = [merged] + parts[2:]
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    sot, eot = vocab["<|startoftext|>"], vocab["<|endoftext|>"]
    special = lambda i, c: {
        "id": i, "content": c, "single_word": False, "lstrip": False, "rstrip": False,
        "normalized": False, "special": True,
    }
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": [special(sot, "<|startoftext|>"), special(eot, "<|endoftext|>")],
        "normalizer": {
            "type": "Sequence",
            "normalizers": [
                {"type": "NFC"},
                {"type": "Replace", "pattern": {"Regex": "\\s+"}, "content": " "},
                {"type": "Lowercase"},
            ],
        },
        "pre_tokenizer": {
            "type": "Sequence",
            "pretokenizers": [
                {
                    "type": "Split",
                    "pattern": {
                        "Regex": "<\\|startoftext\\|>|<\\|endoftext\\|>|'s|'t|'re|'ve|'m|'ll|'d|[\\p{L}]+|[\\p{N}]|[^\\s\\p{L}\\p{N}]+"
                    },
                    "behavior": "Removed",
                    "invert": True,
                },
                {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": False},
            ],
        },
        "post_processor": {
            "type": "RobertaProcessing",
            "sep": ["<|endoftext|>", eot],
            "cls": ["<|startoftext|>", sot],
            "trim_offsets": False,
            "add_prefix_space": False,
        },
        "decoder": {"type": "ByteLevel", "add_prefix_space": True, "trim_offsets": True, "use_regex": True},
        "model": {
            "type": "BPE",
            "dropout": None,
            "unk_token": None,
            "continuing_subword_prefix": "",
            "end_of_word_suffix": "</w>",
            "fuse_unk": False,
            "byte_fallback": False,
            "vocab": vocab,
            "merges": merges,
        },
    }


def bert_tokenizer():
    vocab = {"[PAD]": 0, "[UNK]": 100, "[CLS]": 101, "[SEP]": 102, "[MASK]": 103}
    nxt = 1000
    def add(t):
        nonlocal nxt
        if t not in vocab:
            vocab[t] = nxt
            nxt += 1
    for p in ".,!?'-":
        add(p)
    for c in "abcdefghijklmnopqrstuvwxyz0123456789":
        add(c)
    for c in "abcdefghijklmnopqrstuvwxyz0123456789":
        add("##" + c)
    for w in ["mug", "cup", "chair", "table", "fox", "red", "green", "wooden", "plant", "book", "lamp", "sofa"]:
        add(w)
    special = lambda i, c: {
        "id": i, "content": c, "single_word": False, "lstrip": False, "rstrip": False,
        "normalized": False, "special": True,
    }
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": [special(vocab[t], t) for t in ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]],
        "normalizer": {
            "type": "BertNormalizer", "clean_text": True, "handle_chinese_chars": True,
            "strip_accents": None, "lowercase": True,
        },
        "pre_tokenizer": {"type": "BertPreTokenizer"},
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [
                {"SpecialToken": {"id": "[CLS]", "type_id": 0}},
                {"Sequence": {"id": "A", "type_id": 0}},
                {"SpecialToken": {"id": "[SEP]", "type_id": 0}},
            ],
            "pair": [
                {"SpecialToken": {"id": "[CLS]", "type_id": 0}},
                {"Sequence": {"id": "A", "type_id": 0}},
                {"SpecialToken": {"id": "[SEP]", "type_id": 0}},
                {"Sequence": {"id": "B", "type_id": 1}},
                {"SpecialToken": {"id": "[SEP]", "type_id": 1}},
            ],
            "special_tokens": {
                t: {"id": t, "ids": [vocab[t]], "tokens": [t]} for t in ["[CLS]", "[SEP]"]
            },
        },
        "decoder": {"type": "WordPiece", "prefix": "##", "cleanup": True},
        "model": {
            "type": "WordPiece", "unk_token": "[UNK]", "continuing_subword_prefix": "##",
            "max_input_chars_per_word": 100, "vocab": vocab,
        },
    }


def write_json(obj, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".part"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, ensure_ascii=False, indent=1)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=20250601)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    out = args.out
    save(sam2_encoder(rng), os.path.join(out, "sam2", "encoder.onnx"))
    save(sam2_decoder(rng), os.path.join(out, "sam2", "decoder.onnx"))
    save(clip_visual(rng), os.path.join(out, "clip", "visual.onnx"))
    save(clip_textual(rng), os.path.join(out, "clip", "textual.onnx"))
    write_json(clip_tokenizer(), os.path.join(out, "clip", "tokenizer.json"))
    save(gdino(rng), os.path.join(out, "gdino", "model.onnx"))
    write_json(bert_tokenizer(), os.path.join(out, "gdino", "tokenizer.json"))
    print(f"tiny models written to {out}")


if __name__ == "__main__":
    main()
