"""The ``grounded`` region backend (segment/grounded.py) on tiny random-initialised Grounding DINO and SAM 2.

The models have the real architectures (Swin + BERT Grounding DINO, Hiera SAM 2) at toy sizes, built here
in about a second; the tokenizer is a BERT WordPiece tokenizer from a vocabulary written by the test.
Random weights mean the boxes are arbitrary: the tests check shapes, the data flow (which boxes reach
which SAM 2 call), the user-mask restriction and the pre/post-processing, never detection quality.
"""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from preditor3d.cameras import four_view_rig  # noqa: E402
from preditor3d.segment.grounded import (DINO_WEIGHTS, SAM_WEIGHTS, Detections, GroundedConfig,  # noqa: E402
                                         GroundedDetector, box_mask_overlap, dilate_masks, preflight,
                                         threshold_kwargs)
from preditor3d.types import Views  # noqa: E402
from preditor3d.weights import DamagedWeightsError, MissingWeightsError  # noqa: E402

SIZE = 48     # view resolution
MODEL = 64    # the tiny models' input resolution
WORDS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", ",", "a", "the", "cat", "chicken", "car", "riding",
         "pink", "monster", "with", "sunglasses", "sofa", "red", "pillow", "tail", "object"]


def _tokenizer(folder):
    (folder / "vocab.txt").write_text("\n".join(WORDS) + "\n")
    return transformers.BertTokenizerFast.from_pretrained(str(folder))


def _dino():
    # Config traps (toolchain.md): decoder_layers ≥ 2; d_model a multiple of 32 (GroupNorm(32, d_model)).
    swin = transformers.SwinConfig(image_size=MODEL, patch_size=4, embed_dim=8, depths=[1, 1, 1, 1],
                                   num_heads=[1, 1, 1, 1], window_size=2, out_indices=[2, 3, 4])
    bert = transformers.BertConfig(vocab_size=len(WORDS), hidden_size=16, num_hidden_layers=1,
                                   num_attention_heads=2, intermediate_size=32, max_position_embeddings=64)
    cfg = transformers.GroundingDinoConfig(
        backbone_config=swin, text_config=bert, d_model=32, encoder_layers=1, decoder_layers=2,
        encoder_ffn_dim=32, decoder_ffn_dim=32, encoder_attention_heads=2, decoder_attention_heads=2,
        num_queries=12, max_text_len=32, encoder_n_points=2, decoder_n_points=2)
    return transformers.GroundingDinoForObjectDetection(cfg).eval()


def _sam_config(video: bool = False):
    # Config traps: backbone_feature_sizes match the 64² input (strides 4, 8, 16); the global-attention
    # block (index 3) is the second block of stage 3, not the first block of a pooled stage. The video model's
    # memory attention reads 64-channel memories (hard-coded) and splits object pointers into chunks of that
    # width, so its hidden width must be a multiple of 64 larger than 64: 128 throughout.
    backbone = transformers.Sam2HieraDetConfig(
        hidden_size=8, num_attention_heads=1, image_size=[MODEL, MODEL], blocks_per_stage=[1, 1, 2, 1],
        embed_dim_per_stage=[8, 16, 32, 64], num_attention_heads_per_stage=[1, 1, 1, 1],
        window_size_per_stage=[4, 4, 2, 2], global_attention_blocks=[3],
        window_positional_embedding_background_size=[2, 2])
    vision = transformers.Sam2VisionConfig(backbone_config=backbone, backbone_channel_list=[64, 32, 16, 8],
                                           backbone_feature_sizes=[[16, 16], [8, 8], [4, 4]], fpn_hidden_size=128)
    prompt = transformers.Sam2PromptEncoderConfig(hidden_size=128, image_size=MODEL, patch_size=16,
                                                  mask_input_channels=4)
    decoder = transformers.Sam2MaskDecoderConfig(hidden_size=128, mlp_dim=64, num_hidden_layers=2,
                                                 num_attention_heads=2, iou_head_hidden_dim=32)
    if not video:
        return transformers.Sam2Config(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder)
    return transformers.Sam2VideoConfig(
        vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder, image_size=MODEL,
        memory_attention_hidden_size=128, memory_attention_num_layers=1, memory_attention_feed_forward_hidden_size=64,
        memory_attention_rope_feat_sizes=[4, 4], memory_encoder_hidden_size=128, memory_encoder_output_channels=64,
        mask_downsampler_embed_dim=128, memory_fuser_embed_dim=128, memory_fuser_intermediate_dim=64)


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("tok")
    image_processor = transformers.GroundingDinoImageProcessor(size={"shortest_edge": MODEL, "longest_edge": MODEL})
    processor = transformers.GroundingDinoProcessor(image_processor=image_processor, tokenizer=_tokenizer(folder))
    return _dino(), processor, transformers.Sam2Model(_sam_config()).eval()


def _detector(parts, **config):
    dino, processor, sam = parts
    return GroundedDetector(dino, processor, sam, GroundedConfig(**config))


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(0)
    rgb = rng.random((4, SIZE, SIZE, 3), dtype=np.float32)
    return Views(rgb=rgb, alpha=np.ones((4, SIZE, SIZE), np.float32), rig=four_view_rig(size=SIZE))


def _user_masks():
    m = np.zeros((4, SIZE, SIZE), bool)
    m[0, 8:40, 8:40] = True    # a big square
    m[1, :, : SIZE // 2] = True  # the left half
    m[2, 30:, 30:] = True      # a corner
    return m                   # view 3: no mask at all


def _spy_sam(monkeypatch, det):
    calls = []
    forward = det.sam.forward

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return forward(*args, **kwargs)

    monkeypatch.setattr(det.sam, "forward", spy)
    return calls


# ---------------------------------------------------------------------------------------------- end to end
def test_detect_runs_end_to_end_on_four_views(parts, views):
    det = _detector(parts, box_threshold=0.0, min_overlap=0.0)
    masks = _user_masks()
    r = det.detect(views, views, masks, "a chicken riding a car", "a cat riding a car")
    assert r.original.shape == r.edited.shape == (4, SIZE, SIZE)
    assert r.original.dtype == r.edited.dtype == bool
    assert r.original[:3].any() and r.edited[:3].any()      # threshold 0: every view with a mask has boxes
    assert not r.original[3].any() and not r.edited[3].any()  # no user mask → no box → no region
    assert set(det.timings) == {"ground_original", "segment_original", "ground_edited", "segment_edited"}


def test_boxes_reaching_sam_overlap_the_user_mask(parts, views, monkeypatch):
    det = _detector(parts, box_threshold=0.0, min_overlap=0.5)
    masks = _user_masks()
    all_boxes = det.ground(views.rgb, "cat")
    calls = _spy_sam(monkeypatch, det)
    det.regions(views, "cat.", masks)
    kept = [d.boxes[box_mask_overlap(d.boxes, m) >= 0.5] for d, m in zip(all_boxes, masks)]
    prompted = [k for k in range(4) if len(kept[k])]
    assert len(calls) == len(prompted)
    for call, k in zip(calls, prompted):
        np.testing.assert_allclose(call["input_boxes"][0].numpy(), kept[k] * MODEL / SIZE, rtol=1e-6)
    assert 3 not in prompted


def test_a_box_outside_the_user_mask_never_yields_a_region(parts, views, monkeypatch):
    det = _detector(parts, min_overlap=0.5, clip_to_user_mask=False)
    masks = _user_masks()
    inside = np.array([[10, 10, 30, 30]], np.float32)     # in view 0's square
    outside = np.array([[0, 0, 6, 6]], np.float32)       # left of and above view 0's square, none of view 2's
    boxes = [np.concatenate([inside, outside]), outside, outside, inside]
    monkeypatch.setattr(det, "ground", lambda rgb, concept: [Detections(b, np.ones(len(b), np.float32))
                                                             for b in boxes])
    calls = _spy_sam(monkeypatch, det)
    out = det.regions(views, "cat.", masks)
    # View 0 keeps only its inside box; view 1's box lies in its masked left half; view 2's box misses the
    # corner mask; view 3 has no mask.
    assert len(calls) == 2
    np.testing.assert_allclose(calls[0]["input_boxes"][0].numpy(), inside * MODEL / SIZE)
    np.testing.assert_allclose(calls[1]["input_boxes"][0].numpy(), outside * MODEL / SIZE)
    assert not out[2].any() and not out[3].any()


def test_each_view_is_prompted_with_its_own_boxes_and_its_own_image(parts, views, monkeypatch):
    det = _detector(parts)
    boxes = [np.array([[2.0 + k, 3.0, 20.0 + k, 30.0]] * (k + 1), np.float32) for k in range(4)]
    calls = _spy_sam(monkeypatch, det)
    det.segment(views.rgb, boxes)
    assert len(calls) == 4
    with torch.no_grad():
        full = det.sam.get_image_embeddings(det.sam_pixels(views.rgb))
    for k, call in enumerate(calls):
        assert call["multimask_output"] is False
        assert call["input_boxes"].shape == (1, k + 1, 4)
        np.testing.assert_allclose(call["input_boxes"][0].numpy(), boxes[k] * MODEL / SIZE, rtol=1e-6)
        for got, ref in zip(call["image_embeddings"], full):
            assert got.shape[0] == 1
            torch.testing.assert_close(got, ref[k:k + 1], rtol=1e-4, atol=1e-5)


def test_insertion_grounds_only_the_edited_views_and_deletion_only_the_original(parts, views, monkeypatch):
    det = _detector(parts, box_threshold=0.0, min_overlap=0.0)
    masks = np.ones((4, SIZE, SIZE), bool)
    seen = []
    ground = det.ground
    monkeypatch.setattr(det, "ground", lambda rgb, concept: seen.append(concept) or ground(rgb, concept))
    ins = det.detect(views, views, masks, "a pink monster", "a pink monster with sunglasses")
    assert seen == ["sunglasses."] and not ins.original.any() and ins.edited.any()
    seen.clear()
    dele = det.detect(views, views, masks, "a sofa with a red pillow", "a sofa with no pillow")
    assert seen == ["red pillow."] and dele.original.any() and not dele.edited.any()


def test_grounding_dino_gets_lower_case_text_ending_with_a_dot(parts, views):
    dino, processor, sam = parts
    texts = []

    class Spy:
        def __call__(self, **kwargs):
            texts.extend(kwargs["text"])
            return processor(**kwargs)

        def __getattr__(self, name):
            return getattr(processor, name)

    det = GroundedDetector(dino, Spy(), sam, GroundedConfig(box_threshold=0.0))
    dets = det.ground(views.rgb, "Chicken")
    assert texts == ["chicken."] * 4
    assert len(dets) == 4
    for d in dets:
        assert d.boxes.shape[1] == 4 and len(d.scores) == len(d.boxes) == 12  # threshold 0 keeps every query
        assert (d.boxes >= 0).all() and (d.boxes <= SIZE).all()
        assert (d.boxes[:, 2] >= d.boxes[:, 0]).all() and (d.boxes[:, 3] >= d.boxes[:, 1]).all()


def test_box_threshold_filters_detections(parts, views):
    scores = _detector(parts, box_threshold=0.0).ground(views.rgb, "cat")
    cut = float(np.median(scores[0].scores))
    high = _detector(parts, box_threshold=cut).ground(views.rgb, "cat")
    np.testing.assert_allclose(np.sort(high[0].scores), np.sort(scores[0].scores[scores[0].scores > cut]))


# ---------------------------------------------------------------------------------------------- tracking
@pytest.fixture(scope="module")
def tracker(parts):
    """A tiny random SAM 2 video model whose object-score head says "present", so that a tracked view's mask
    is the memory-conditioned decoder's (random) mask rather than SAM 2's "no object" fill."""
    torch.manual_seed(3)
    video = transformers.Sam2VideoModel(_sam_config(video=True)).eval()
    with torch.no_grad():
        video.mask_decoder.pred_obj_score_head.layers[-1].bias.fill_(20.0)
    return video


BOXES = [np.array([[8, 8, 40, 40]], np.float32), np.array([[4, 10, 30, 44]], np.float32),
         np.array([[12, 2, 46, 30]], np.float32), np.zeros((0, 4), np.float32)]  # view 3: Grounding DINO finds none


def _fixed_boxes(monkeypatch, det, boxes=BOXES):
    monkeypatch.setattr(det, "ground", lambda rgb, concept: [Detections(b, np.ones(len(b), np.float32))
                                                             for b in boxes])


def _spy_tracker(monkeypatch, det):
    calls = []
    forward = det.tracker.forward

    def spy(*args, **kwargs):
        session = kwargs["inference_session"] if "inference_session" in kwargs else args[0]
        frame = kwargs["frame_idx"]
        prompt = session.mask_inputs_per_obj[0].get(frame) if 0 in session.obj_with_new_inputs else None
        out = forward(*args, **kwargs)
        calls.append((frame, None if prompt is None else prompt.clone(), out.pred_masks.clone()))
        return out

    monkeypatch.setattr(det.tracker, "forward", spy)
    return calls


def test_a_view_without_a_box_gets_the_region_sam2_tracks_into_it(parts, tracker, views, monkeypatch):
    dino, processor, sam = parts
    det = GroundedDetector(dino, processor, sam, GroundedConfig(min_overlap=0.0), tracker=tracker)
    plain = GroundedDetector(dino, processor, sam, GroundedConfig(min_overlap=0.0))
    _fixed_boxes(monkeypatch, det)
    _fixed_boxes(monkeypatch, plain)
    calls = _spy_tracker(monkeypatch, det)
    masks = np.ones((4, SIZE, SIZE), bool)
    out = det.regions(views, "cat.", masks, "original")
    ref = plain.regions(views, "cat.", masks)
    # Views with boxes keep their own SAM 2 masks; without tracking view 3 would be empty.
    np.testing.assert_array_equal(out[:3], ref[:3])
    assert ref[:3].any() and not ref[3].any()
    # The tracker saw views 0-2 as conditioning frames prompted with exactly those masks (at its input size)...
    prompted = [(f, p) for f, p, _ in calls if p is not None]
    assert [f for f, _ in prompted] == [0, 1, 2]
    for f, p in prompted:
        expect = torch.nn.functional.interpolate(torch.from_numpy(ref[f]).float()[None, None], size=(MODEL, MODEL),
                                                 mode="bilinear", antialias=True) >= 0.5
        assert torch.equal(p.bool(), expect)
    # ... and view 3 as a tracked frame, in rig order after them; its region is that frame's mask, upsampled.
    tracked = [(f, m) for f, p, m in calls if p is None and f == 3]
    assert len(tracked) == 1 and [f for f, _, _ in calls].index(3) > 2
    expect3 = det.upsample_masks(tracked[0][1][:, 0], (SIZE, SIZE)).any(dim=0).numpy()
    assert expect3.any()
    np.testing.assert_array_equal(out[3], expect3)
    assert "track_original" in det.timings


def test_the_tracked_region_comes_from_the_other_views_memory(parts, tracker, views, monkeypatch):
    """Same view 3, other prompts on views 0-2: the tracked logits change, so view 3's region is carried from
    the other views (SAM 2's memory), not segmented on its own."""
    dino, processor, sam = parts
    det = GroundedDetector(dino, processor, sam, GroundedConfig(min_overlap=0.0), tracker=tracker)
    a = np.zeros((4, SIZE, SIZE), bool)
    a[:3, 5:30, 5:30] = True
    b = np.zeros((4, SIZE, SIZE), bool)
    b[:3, 20:46, 18:44] = True
    logits = []
    for prompts in (a, b):
        calls = _spy_tracker(monkeypatch, det)
        det.track(views.rgb, prompts, [0, 1, 2])
        logits.append(next(m for f, p, m in calls if f == 3 and p is None))
        monkeypatch.undo()
    assert not torch.allclose(logits[0], logits[1])
    # The prompted views are returned as given; a prompt on view 2 only is propagated backwards to 0 and 1.
    out = det.track(views.rgb, a, [2])
    np.testing.assert_array_equal(out[2], a[2])
    assert out[:2].any()


def test_tracking_respects_the_user_masks_and_the_switch(parts, tracker, views, monkeypatch):
    dino, processor, sam = parts
    masks = np.ones((4, SIZE, SIZE), bool)
    masks[3] = False  # the user says nothing changes in view 3: never tracked into
    det = GroundedDetector(dino, processor, sam, GroundedConfig(min_overlap=0.0), tracker=tracker)
    _fixed_boxes(monkeypatch, det)
    calls = _spy_tracker(monkeypatch, det)
    assert not det.regions(views, "cat.", masks)[3].any() and not calls
    off = GroundedDetector(dino, processor, sam, GroundedConfig(min_overlap=0.0, track=False), tracker=tracker)
    _fixed_boxes(monkeypatch, off)
    assert not off.regions(views, "cat.", np.ones((4, SIZE, SIZE), bool))[3].any()
    # A tracked region must overlap the view's user mask like a box must: a one-pixel mask it misses drops it.
    strict = GroundedDetector(dino, processor, sam, GroundedConfig(min_overlap=1.0), tracker=tracker)
    _fixed_boxes(monkeypatch, strict, [np.array([[0, 0, SIZE, SIZE]], np.float32)] * 3 + [BOXES[3]])
    full = np.ones((4, SIZE, SIZE), bool)
    free = strict.regions(views, "cat.", full)
    tiny = full.copy()
    tiny[3] = False
    miss = np.argwhere(~free[3])
    assert free[3].any() and len(miss)  # the tracked region covers part of view 3, not all of it
    tiny[3, miss[0][0], miss[0][1]] = True  # view 3's user mask: one pixel the tracked region does not cover
    assert not strict.regions(views, "cat.", tiny)[3].any()


# ---------------------------------------------------------------------------------------------- automatic masks
def test_auto_masks_grow_and_shrink_with_dilation(parts, views):
    det = _detector(parts, box_threshold=0.0)
    base = det.auto_masks(views, "chicken", 0)
    assert base.shape == (4, SIZE, SIZE) and base.dtype == bool and base.any()
    np.testing.assert_array_equal(base, det.regions(views, "chicken.", None))
    grown, shrunk = det.auto_masks(views, "chicken", 3), det.auto_masks(views, "chicken", -3)
    assert (grown >= base).all() and (shrunk <= base).all()
    np.testing.assert_array_equal(grown, dilate_masks(base, 3))


def test_auto_masks_need_a_concept(parts, views):
    with pytest.raises(ValueError, match="need a concept"):
        _detector(parts).auto_masks(views, "", 5)


def test_dilate_masks_is_an_exact_euclidean_disk():
    m = np.zeros((2, 31, 31), bool)
    m[0, 15, 15] = True
    out = dilate_masks(m, 5)
    yy, xx = np.mgrid[:31, :31]
    np.testing.assert_array_equal(out[0], (yy - 15) ** 2 + (xx - 15) ** 2 <= 25)
    assert not out[1].any()
    square = np.zeros((1, 31, 31), bool)
    square[0, 5:26, 5:26] = True
    np.testing.assert_array_equal(dilate_masks(square, -3)[0], np.pad(np.ones((15, 15), bool), 8))
    np.testing.assert_array_equal(dilate_masks(square, 0), square)
    with pytest.raises(ValueError, match="whole number"):
        dilate_masks(square, 1.5)


# ---------------------------------------------------------------------------------------------- pieces
def test_box_mask_overlap_is_the_shared_fraction_of_the_smaller():
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True  # 100 pixels
    boxes = np.array([[5, 5, 15, 15],    # exactly the mask
                      [0, 0, 20, 20],    # contains the mask
                      [7, 7, 9, 9],      # inside the mask
                      [10, 5, 20, 15],   # half of its 100 pixels inside
                      [16, 16, 20, 20],  # outside
                      [3, 3, 3, 9]], np.float32)  # empty
    np.testing.assert_allclose(box_mask_overlap(boxes, mask), [1, 1, 1, 0.5, 0, 0])
    assert box_mask_overlap(boxes, np.zeros((20, 20), bool)).tolist() == [0] * 6


def test_threshold_keyword_follows_the_signature():
    def new(outputs, input_ids=None, threshold=0.25, text_threshold=0.25, target_sizes=None):
        ...

    def old(outputs, input_ids, box_threshold=0.25, text_threshold=0.25, target_sizes=None):
        ...

    assert threshold_kwargs(new, 0.4, 0.3) == {"threshold": 0.4, "text_threshold": 0.3}
    assert threshold_kwargs(old, 0.4, 0.3) == {"box_threshold": 0.4, "text_threshold": 0.3}
    with pytest.raises(RuntimeError, match="neither"):
        threshold_kwargs(lambda outputs: None, 0.4, 0.3)


def test_sam_preprocessing_and_mask_postprocessing(parts):
    det = _detector(parts)
    rgb = np.full((2, SIZE, 30, 3), 0.5, np.float32)
    x = det.sam_pixels(rgb)
    assert x.shape == (2, 3, MODEL, MODEL)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(x[0, :, 10, 10].numpy(), (0.5 - mean) / std, rtol=1e-5)
    np.testing.assert_allclose(det.sam_boxes(np.array([[0, 0, 30, SIZE]]), (SIZE, 30))[0].numpy(),
                               [[0, 0, MODEL, MODEL]])
    logits = torch.full((1, 16, 16), -1.0)
    logits[0, :, :8] = 1.0  # left half positive
    up = det.upsample_masks(logits, (SIZE, SIZE))
    assert up.shape == (1, SIZE, SIZE) and up.dtype == torch.bool
    assert up[0, :, : SIZE // 2].all() and not up[0, :, SIZE // 2:].any()


# ---------------------------------------------------------------------------------------------- loading and errors
@pytest.fixture(scope="module")
def checkpoints(parts, tmp_path_factory):
    """The tiny models saved in the real layouts; SAM 2 as a ``sam2_video`` checkpoint like facebook/sam2.1-*."""
    dino, processor, _ = parts
    root = tmp_path_factory.mktemp("weights")
    dino.save_pretrained(root / "dino")
    processor.save_pretrained(root / "dino")
    torch.manual_seed(1)
    transformers.Sam2VideoModel(_sam_config(video=True)).save_pretrained(root / "sam")
    (root / "sam" / "preprocessor_config.json").write_text(json.dumps(
        {"image_mean": [0.5, 0.5, 0.5], "image_std": [0.25, 0.25, 0.25], "size": {"height": MODEL, "width": MODEL}}))
    return root


def test_from_options_loads_local_checkpoints(checkpoints, views, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    det = GroundedDetector.from_options(weights_dino=str(checkpoints / "dino"), weights_sam=str(checkpoints / "sam"),
                                        box_threshold=0.0, min_overlap=0.0)
    assert det.config.box_threshold == 0.0 and det.sam_input_size == (MODEL, MODEL)
    # A sam2_video checkpoint (facebook/sam2.1-*) also gives the tracker, with the same image weights.
    assert isinstance(det.tracker, transformers.Sam2VideoModel)
    for name, tensor in det.sam.state_dict().items():
        assert torch.equal(tensor, det.tracker.state_dict()[name]), name
    untracked = GroundedDetector.from_options(weights_dino=str(checkpoints / "dino"),
                                              weights_sam=str(checkpoints / "sam"), track=False)
    assert untracked.tracker is None
    torch.testing.assert_close(det.sam_mean.flatten(), torch.full((3,), 0.5))
    r = det.detect(views, views, np.ones((4, SIZE, SIZE), bool), "a chicken riding a car", "a cat riding a car")
    assert r.original.shape == (4, SIZE, SIZE)


def test_registry_builds_the_grounded_backend(checkpoints):
    from preditor3d.segment import DETECTORS

    det = DETECTORS.create("grounded", weights_dino=str(checkpoints / "dino"), weights_sam=str(checkpoints / "sam"))
    assert isinstance(det, GroundedDetector)


def test_missing_weights_is_one_clear_error_naming_both_repositories(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.delenv("PREDITOR3D_WEIGHTS", raising=False)
    with pytest.raises(MissingWeightsError) as err:
        GroundedDetector.from_options()
    msg = str(err.value)
    for needle in (DINO_WEIGHTS.repo_id, SAM_WEIGHTS.repo_id, "--weights-dino", "--weights-sam"):
        assert needle in msg
    with pytest.raises(MissingWeightsError, match="grounding-dino-tiny"):
        GroundedDetector.from_options(weights_dino=str(tmp_path / "nowhere"), weights_sam=str(tmp_path))


def test_input_errors_name_the_problem(parts, views):
    det = _detector(parts)
    with pytest.raises(ValueError, match="user masks must be 4 masks of 48×48"):
        det.detect(views, views, np.ones((3, SIZE, SIZE), bool), "a chicken", "a cat")
    with pytest.raises(ValueError, match="needs the source and target prompts"):
        det.detect(views, views, np.ones((4, SIZE, SIZE), bool), None, "a cat")
    with pytest.raises(ValueError, match="no changing concept"):
        det.detect(views, views, np.ones((4, SIZE, SIZE), bool), "a cat sitting", "a cat standing")
    with pytest.raises(ValueError, match="box_threshold must be in"):
        GroundedConfig(box_threshold=1.5)
    with pytest.raises(ValueError, match="one \\(K,4\\) array per view"):
        det.segment(views.rgb, [np.zeros((0, 4))])


def test_explicit_concepts_override_the_prompts(parts, views, monkeypatch):
    det = _detector(parts, box_threshold=0.0, source_concept="Chicken", target_concept=None)
    seen = []
    ground = det.ground
    monkeypatch.setattr(det, "ground", lambda rgb, concept: seen.append(concept) or ground(rgb, concept))
    r = det.detect(views, views, np.ones((4, SIZE, SIZE), bool))
    assert seen == ["chicken."] and r.original.any() and not r.edited.any()


# ---------------------------------------------------------------------------------------------- preflight
def test_preflight_of_good_checkpoints_imports_no_learned_library(checkpoints):
    assert preflight(checkpoints / "dino", checkpoints / "sam") == {"dino": checkpoints / "dino",
                                                                    "sam": checkpoints / "sam"}
    code = ("import sys; from preditor3d.segment.grounded import preflight; preflight(sys.argv[1], sys.argv[2]); "
            "print(sorted(m for m in ('torch', 'transformers', 'safetensors') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, str(checkpoints / "dino"), str(checkpoints / "sam")],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _write(rel, text):
    return lambda root: (root / rel).write_text(text)


def _unlink(rel):
    return lambda root: (root / rel).unlink()


def _edit_json(rel, **changes):
    def damage(root):
        data = json.loads((root / rel).read_text())
        data.update(changes)
        (root / rel).write_text(json.dumps(data))
    return damage


def _truncate(rel):
    def damage(root):
        data = (root / rel).read_bytes()
        (root / rel).write_bytes(data[: len(data) - 1000])
    return damage


def _swap_configs(root):
    dino, sam = (root / "dino" / "config.json").read_text(), (root / "sam" / "config.json").read_text()
    (root / "dino" / "config.json").write_text(sam)
    (root / "sam" / "config.json").write_text(dino)


#: damage → (how, the file named, what the message says, the repository to download)
DAMAGE = {
    "missing dino config": (_unlink("dino/config.json"), "dino", "lacks config.json", DINO_WEIGHTS.repo_id),
    "invalid JSON dino config": (_write("dino/config.json", '{"a": 1,}'), "dino/config.json",
                                 "is not valid JSON .line 1", DINO_WEIGHTS.repo_id),
    "sam config is a list": (_write("sam/config.json", "[]"), "sam/config.json", "is a JSON list",
                             SAM_WEIGHTS.repo_id),
    "swapped folders": (_swap_configs, "dino/config.json", "describes a 'sam2_video' model, not Grounding DINO",
                        DINO_WEIGHTS.repo_id),
    "dino tokenizer without vocabulary": (_unlink("dino/tokenizer.json"), "dino/vocab.txt",
                                          "is missing .the tokenizer needs tokenizer.json or vocab.txt",
                                          DINO_WEIGHTS.repo_id),
    "empty dino tokenizer.json": (_write("dino/tokenizer.json", ""), "dino/tokenizer.json", "is not valid JSON",
                                  DINO_WEIGHTS.repo_id),
    "invalid dino tokenizer_config.json": (_write("dino/tokenizer_config.json", "{"), "dino/tokenizer_config.json",
                                           "is not valid JSON", DINO_WEIGHTS.repo_id),
    "tokenizer larger than the text model": (
        lambda root: _edit_json("dino/config.json", text_config={
            **json.loads((root / "dino" / "config.json").read_text())["text_config"], "vocab_size": 5})(root),
        "dino", "tokenizer of 22 tokens but the text model has only 5", DINO_WEIGHTS.repo_id),
    "no image processor config": (_unlink("dino/processor_config.json"), "dino/preprocessor_config.json",
                                  "is missing .nor is processor_config.json", DINO_WEIGHTS.repo_id),
    "truncated sam weights": (_truncate("sam/model.safetensors"), "sam/model.safetensors", "is truncated",
                              SAM_WEIGHTS.repo_id),
    "garbage dino header": (lambda root: (root / "dino" / "model.safetensors").write_bytes(b"\xff" * 64),
                            "dino/model.safetensors", "has no readable safetensors header", DINO_WEIGHTS.repo_id),
    "missing sam weights": (_unlink("sam/model.safetensors"), "sam", "lacks model.safetensors", SAM_WEIGHTS.repo_id),
    "sam normalisation not numbers": (_edit_json("sam/preprocessor_config.json", image_mean="grey"),
                                      "sam/preprocessor_config.json", "has no usable image_mean/image_std",
                                      SAM_WEIGHTS.repo_id),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_preflight_refuses_damaged_checkpoints_in_one_line_naming_the_file(checkpoints, tmp_path, damage):
    how, rel, needle, repo = DAMAGE[damage]
    root = shutil.copytree(checkpoints, tmp_path / "weights")
    how(root)
    with pytest.raises(DamagedWeightsError, match=needle) as err:
        preflight(root / "dino", root / "sam")
    msg = str(err.value)
    assert "\n" not in msg and str(root / rel) in msg and f"huggingface-cli download {repo}" in msg
    with pytest.raises(DamagedWeightsError):  # from_options runs it before importing any model class
        GroundedDetector.from_options(weights_dino=str(root / "dino"), weights_sam=str(root / "sam"))


def test_a_checkpoint_missing_a_tensor_is_refused_not_initialised_at_random(checkpoints, tmp_path, monkeypatch):
    from safetensors.torch import load_file, save_file

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = shutil.copytree(checkpoints, tmp_path / "weights")
    path = root / "sam" / "model.safetensors"
    state = load_file(str(path))
    name = next(k for k in sorted(state) if "mask_decoder" in k)
    del state[name]
    save_file(state, str(path), metadata={"format": "pt"})
    with pytest.raises(DamagedWeightsError, match=r"sam/model.safetensors does not hold SAM 2's tensors: 1 missing") as err:
        GroundedDetector.from_options(weights_dino=str(root / "dino"), weights_sam=str(root / "sam"))
    assert "\n" not in str(err.value)


def test_a_config_of_wrong_types_names_the_folder(checkpoints, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = shutil.copytree(checkpoints, tmp_path / "weights")
    _edit_json("dino/config.json", d_model="wide")(root)
    with pytest.raises(DamagedWeightsError, match=f"{root / 'dino' / 'config.json'} could not be loaded as Grounding "
                                                  "DINO's config .*d_model") as err:
        GroundedDetector.from_options(weights_dino=str(root / "dino"), weights_sam=str(root / "sam"))
    assert "\n" not in str(err.value)


def test_the_device_is_checked_first(checkpoints, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="^--device cuda: no CUDA GPU is visible"):
        GroundedDetector.from_options(weights_dino=str(checkpoints / "dino"), weights_sam=str(checkpoints / "sam"),
                                      device="cuda")
    with pytest.raises(ValueError, match="must be one of cpu, cuda, cuda:N, mps"):
        GroundedDetector.from_options(device="gpu")
