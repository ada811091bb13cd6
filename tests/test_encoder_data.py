"""Encoder corpus checks, multi-robot windows and the data-scaling segments."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crossbfm.encoder import (
    ClipSpan,
    EncoderConfig,
    EncoderCorpus,
    MultiRobotWindowDataset,
    plan_variants,
    scaling_spans,
)
from crossbfm.encoder.synthetic import synthetic_corpus
from crossbfm.encoder.variants import segment_lengths
from crossbfm.errors import ConfigError, InputError


@pytest.fixture(scope="module")
def corpus() -> EncoderCorpus:
    return synthetic_corpus(frames=300)


def test_corpus_refuses_mismatched_timelines_and_bad_values(corpus):
    features = {r: dict(c) for r, c in corpus.features.items()}
    features["robot_b"]["clip01"] = features["robot_b"]["clip01"][:-3]
    with pytest.raises(InputError, match="clip 'clip01' robot 'robot_b'.*frames"):
        dataclasses.replace(corpus, features=features)
    features = {r: dict(c) for r, c in corpus.features.items()}
    broken = features["robot_c"]["clip02"].copy()
    broken[17, 5] = np.nan
    features["robot_c"]["clip02"] = broken
    with pytest.raises(InputError, match="robot 'robot_c'.*frame 17, column 5"):
        dataclasses.replace(corpus, features=features)
    with pytest.raises(InputError, match="clip 'clip00': no latent labels"):
        dataclasses.replace(corpus, labels={k: v for k, v in corpus.labels.items() if k != "clip00"})


def test_one_window_index_gives_the_same_window_for_every_robot(corpus):
    data = MultiRobotWindowDataset(corpus, corpus.robots, corpus.full_spans(), window_frames=64, seed=3)
    for epoch in (0, 1):
        data.set_epoch(epoch)
        windows = data.epoch_windows(epoch)
        for index in range(len(data)):
            span, start, frames = windows[index]
            clip = data.spans[span].clip
            features, labels, count = data[index]
            assert count == frames == 64
            np.testing.assert_array_equal(labels, corpus.labels[clip][start : start + 64])
            for r, robot in enumerate(corpus.robots):
                np.testing.assert_array_equal(features[r], corpus.features[robot][clip][start : start + 64])
        # non-overlapping windows inside each clip, as many as fit
        for span_index, span in enumerate(data.spans):
            starts = np.sort(windows[windows[:, 0] == span_index, 1])
            assert len(starts) == span.frames // 64
            assert np.all(np.diff(starts) >= 64) and starts[-1] + 64 <= span.stop
    assert not np.array_equal(data.epoch_windows(0), data.epoch_windows(1))
    np.testing.assert_array_equal(data.epoch_windows(1), data.epoch_windows(1))


def test_batches_stack_windows_times_robots_with_shared_labels_and_padding(corpus):
    spans = (*scaling_spans(corpus, 0.6, fps_hz=30.0, seed=0), ClipSpan("clip03", 10, 50))
    data = MultiRobotWindowDataset(corpus, corpus.robots, spans, window_frames=64, seed=0)
    batches = list(data.batches(0, batch_windows=3))
    assert sum(len(b.features) for b in batches) == 3 * len(data)
    first = batches[0]
    assert first.features.shape == (9, 64, 163) and first.labels.shape == (9, 64, 256)
    for w in range(3):  # robots of one window share its label and its valid frames
        rows = slice(3 * w, 3 * w + 3)
        assert (first.labels[rows] == first.labels[3 * w]).all()
        assert (first.valid[rows] == first.valid[3 * w]).all()
    short = [b for b in batches if not b.valid.all()]
    assert len(short) == 1 and (~short[0].valid).sum() == 3 * (64 - 40)  # the 40-frame span x 3 robots
    padding = ~short[0].valid
    assert (short[0].features[padding] == 0).all() and (short[0].labels[padding] == 0).all()


def test_scaling_segments_cover_the_fraction_of_every_clip_without_overlap(corpus):
    for fraction in (0.2, 0.5, 1.0):
        spans = scaling_spans(corpus, fraction, fps_hz=30.0, seed=1)
        assert {s.clip for s in spans} == set(corpus.train_clips)
        for clip in corpus.train_clips:
            mine = sorted((s for s in spans if s.clip == clip), key=lambda s: s.start)
            assert sum(s.frames for s in mine) == round(fraction * corpus.clip_frames(clip))
            assert all(45 <= s.frames <= 90 for s in mine)
            assert all(a.stop <= b.start for a, b in zip(mine, mine[1:], strict=False))
            assert mine[0].start >= 0 and mine[-1].stop <= corpus.clip_frames(clip)
    assert scaling_spans(corpus, 0.5, fps_hz=30.0, seed=1) == scaling_spans(corpus, 0.5, fps_hz=30.0, seed=1)
    assert scaling_spans(corpus, 0.5, fps_hz=30.0, seed=1) != scaling_spans(corpus, 0.5, fps_hz=30.0, seed=2)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 2000), st.integers(0, 1000))
def test_segment_lengths_add_up_within_bounds(target, seed):
    lengths = segment_lengths(target, 45, 90, np.random.default_rng(seed))
    assert sum(lengths) == target
    if target >= 45:
        assert all(45 <= n <= 90 for n in lengths)
    else:
        assert lengths == [target]


def test_variant_plan_names_and_shapes():
    specs = plan_variants(
        ["b", "a", "c"],
        EncoderConfig(),
        per_robot_hidden=512,
        leave_one_robot_out=True,
        data_fractions=(0.25,),
        widths=(128,),
        bidirectional=True,
    )
    by_name = {s.name: s for s in specs}
    assert list(by_name) == [
        "unified", "per_robot__a", "per_robot__b", "per_robot__c", "loro__a", "loro__b", "loro__c",
        "fraction__0.25", "width__128", "bidirectional",
    ]  # fmt: skip
    assert by_name["per_robot__b"].model.hidden == 512 and by_name["per_robot__b"].train_robots == ("b",)
    assert by_name["loro__a"].train_robots == ("b", "c") and by_name["loro__a"].eval_robots == ("a", "b", "c")
    assert not by_name["bidirectional"].model.causal and by_name["width__128"].model.hidden == 128
    with pytest.raises(ConfigError, match="fraction"):
        plan_variants(["a"], EncoderConfig(), data_fractions=(1.5,))
    with pytest.raises(ConfigError, match="at least 2 robots"):
        plan_variants(["a"], EncoderConfig(), leave_one_robot_out=True)
