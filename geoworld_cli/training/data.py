"""Training data for ``sft`` and ``grl``: padded step windows drawn from the training videos.

Both stages learn from windows of consecutive annotated steps of one video. A window of l steps
starting at segment i has the l + 1 observations x_1 = pre(segment i), x_{k+1} = post(segment
i+k-1) and the actions of segments i..i+l-1 — the same keys as an episode of
``data/episodes.py`` (its windows follow ``Video.segments`` order; the convention only moves the
clip times, which the extract fixed already).

* SFT: every training video's whole step sequence x_1..x_{n+1}, a_1..a_n, cut into windows of
  ``window`` steps at every start (a video with n < window steps is one window of n steps).
* GRL: every training episode of horizon h for ``min_horizon <= h <= horizon``.

Windows are padded at the end to a common length L with a mask (B, L) that is True on real
steps; padded observations repeat the last real one and padded actions are 0, so every value is
finite. Only videos labelled ``train`` are ever used; a validation set is carved from them by
video (:func:`split_train_val`, seeded). Batches are drawn with replacement from a
``torch.Generator`` whose state the trainer checkpoints, so sampling resumes exactly; every
rank draws the same global batch and keeps its slice.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from geoworld_cli.data.types import Episode, ProcedureDataset, Video
from geoworld_cli.errors import DataError
from geoworld_cli.training.losses import Batch

TRAIN_SPLIT = "train"
#: The label :func:`validation_view` gives the held-out training videos.
VAL_SPLIT = "val"


def split_train_val(
    video_ids: Iterable[str], val_fraction: float, seed: int
) -> tuple[list[str], list[str]]:
    """Carve a validation set out of the training videos, by video.

    The ids are sorted, permuted with ``torch.Generator().manual_seed(seed)``, and the first
    ``round(val_fraction · n)`` (at least 1 when ``val_fraction > 0`` and n >= 2, at most
    n - 1) become validation. Returns (train ids, val ids), each sorted.
    """
    ids = sorted(set(video_ids))
    n = len(ids)
    n_val = round(val_fraction * n)
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    else:
        n_val = 0
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g).tolist()
    val = sorted(ids[i] for i in perm[:n_val])
    train = sorted(ids[i] for i in perm[n_val:])
    return train, val


def video_windows(video: Video, length: int, exact: bool = False) -> list[Episode]:
    """Windows of ``length`` consecutive segments at every start, as :class:`Episode` objects.

    A video with fewer segments gives one window of all of them, or none when ``exact``.
    """
    segs = video.segments
    n = len(segs)
    if n == 0 or (exact and n < length):
        return []
    size = min(length, n)
    out = []
    for i in range(n - size + 1):
        window = range(i, i + size)
        out.append(
            Episode(
                episode_id=f"{video.video_id}/W{size}/{i}",
                video_id=video.video_id,
                task_id=video.task_id,
                split=str(video.split),
                horizon=size,
                actions=tuple(segs[j].action for j in window),
                step_numbers=tuple(segs[j].step for j in window),
                starts=tuple(segs[j].start for j in window),
                ends=tuple(segs[j].end for j in window),
                segment_indices=tuple(window),
            )
        )
    return out


@dataclass
class WindowSet:
    """Padded windows over a table of unique observations.

    Attributes:
        features: (U, D) float32, one row per distinct observation.
        rows: (N, L+1) long, the observation rows of each window (padding repeats the last).
        actions: (N, L) long step labels (padding 0).
        mask: (N, L) bool, True on real steps.
        video_ids: the video of each window.
    """

    features: Tensor
    rows: Tensor
    actions: Tensor
    mask: Tensor
    video_ids: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    @property
    def length(self) -> int:
        """L, the padded number of steps."""
        return int(self.actions.shape[1])

    def batch(self, index: Tensor, device: torch.device | str = "cpu") -> Batch:
        """The windows ``index`` (n,) as a :class:`Batch` (features (n, L+1, D)) on ``device``."""
        return Batch(
            features=self.features[self.rows[index]].to(device),
            actions=self.actions[index].to(device),
            mask=self.mask[index].to(device),
        )

    def sample(
        self,
        generator: torch.Generator,
        global_batch: int,
        rank: int = 0,
        world: int = 1,
        device: torch.device | str = "cpu",
    ) -> Batch:
        """Draw ``global_batch`` windows uniformly with replacement; return slice ``rank``."""
        if len(self) == 0:
            raise DataError("<training windows>", None, "no windows to sample from")
        index = torch.randint(len(self), (global_batch,), generator=generator)
        per_rank = global_batch // world
        return self.batch(index[rank * per_rank : (rank + 1) * per_rank], device)

    def batches(
        self,
        batch_size: int,
        rank: int = 0,
        world: int = 1,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> Iterator[tuple[Batch, int]]:
        """Every window once, in chunks of ``batch_size``; rank r gets chunks r, r + world, ...

        The windows go in a fixed permutation (``seed``) rather than video order, so that a
        chunk mixes videos like a training batch does (the InfoNCE terms take their negatives
        from the batch). Yields (batch, number of windows).
        """
        order = torch.randperm(len(self), generator=torch.Generator().manual_seed(seed))
        for k, start in enumerate(range(0, len(self), batch_size)):
            if k % world != rank:
                continue
            index = order[start : start + batch_size]
            yield self.batch(index, device), int(index.numel())


def build_window_set(
    features: np.ndarray | Tensor,
    keys: Sequence[tuple[str, int, str]],
    windows: Sequence[Episode],
    length: int,
) -> WindowSet:
    """Pad ``windows`` to ``length`` steps over a feature table.

    ``features`` (R, D) holds the observation of ``keys[r]`` in row r; every window's
    observation keys must be among ``keys``.
    """
    index = {k: i for i, k in enumerate(keys)}
    n = len(windows)
    rows = torch.zeros(n, length + 1, dtype=torch.long)
    actions = torch.zeros(n, length, dtype=torch.long)
    mask = torch.zeros(n, length, dtype=torch.bool)
    for i, ep in enumerate(windows):
        h = ep.horizon
        if h > length:
            raise ValueError(f"window {ep.episode_id} has {h} steps > length {length}")
        r = [index[k] for k in ep.observation_keys()]
        rows[i, : h + 1] = torch.tensor(r)
        rows[i, h + 1 :] = r[-1]
        actions[i, :h] = torch.tensor(ep.actions)
        mask[i, :h] = True
    feats = torch.as_tensor(np.asarray(features, dtype=np.float32))
    return WindowSet(feats, rows, actions, mask, [e.video_id for e in windows])


@dataclass
class TrainingData:
    """Train and validation windows plus what was left out."""

    train: WindowSet
    val: WindowSet
    train_videos: list[str]
    val_videos: list[str]
    dropped_windows: int
    dropped_videos: dict[str, str]

    def summary(self) -> dict[str, object]:
        return {
            "train_videos": len(self.train_videos),
            "val_videos": len(self.val_videos),
            "train_windows": len(self.train),
            "val_windows": len(self.val),
            "window_steps": self.train.length,
            "dropped_windows": self.dropped_windows,
            "dropped_videos": len(self.dropped_videos),
        }


def training_videos(ds: ProcedureDataset, source: object = "<dataset>") -> list[Video]:
    """The videos labelled ``train`` (in dataset order); DataError when there are none."""
    videos = [v for v in ds.videos.values() if v.split == TRAIN_SPLIT and v.segments]
    if not videos:
        labels = sorted({str(v.split) for v in ds.videos.values()})
        raise DataError(
            source,
            None,
            f"no video with split label '{TRAIN_SPLIT}' and annotated steps (labels present: "
            f"{', '.join(labels) or 'none'}); extract a dataset with a train/test split "
            "(e.g. --split pdpp)",
        )
    return videos


def validation_view(
    ds: ProcedureDataset, val_fraction: float, val_seed: int
) -> tuple[ProcedureDataset, list[str]]:
    """A copy of ``ds`` whose held-out training videos carry the split label ``"val"``.

    The held-out videos are exactly the ones ``sft`` and ``grl`` validate on with the same
    ``val_fraction`` and ``val_seed`` (:func:`split_train_val` over :func:`training_videos`).
    Everything that reads the ``"train"`` label then leaves them out — the retrieval
    database, the step prior, the task vocabulary — so planning ``"val"`` episodes touches no
    test video and sees no held-out video as training data. Returns (view, val video ids).
    """
    import dataclasses

    all_ids = sorted(v.video_id for v in training_videos(ds, getattr(ds, "root", "<dataset>")))
    _, val_ids = split_train_val(all_ids, val_fraction, val_seed)
    held = set(val_ids)
    videos = {
        vid: dataclasses.replace(v, split=VAL_SPLIT) if vid in held else v
        for vid, v in ds.videos.items()
    }
    return dataclasses.replace(ds, videos=videos), val_ids


def build_training_data(
    store,
    ds: ProcedureDataset,
    make_windows,
    length: int,
    val_fraction: float,
    seed: int,
) -> TrainingData:
    """Windows of the training videos, split into train/validation by video.

    Args:
        store: the ``FeatureStore`` of the extract (``lookup``, ``available``, ``root``).
        ds: the extracted dataset with split labels (``store.dataset()``).
        make_windows: video -> list of windows (Episodes), e.g. :func:`sft_windows`.
        length: pad every window to this many steps.
        val_fraction, seed: see :func:`split_train_val`.
    """
    videos = training_videos(ds, store.root)
    candidates = [w for v in videos for w in make_windows(v)]
    kept = store.available(candidates)  # drops windows of videos whose extract failed
    dropped, dropped_videos = kept.dropped, dict(kept.dropped_videos)
    with_windows = sorted({w.video_id for w in kept})
    if not with_windows:
        raise DataError(
            store.root,
            None,
            f"none of the {len(videos)} training videos has features for a whole window "
            f"(dropped {dropped}); check extract/failures.parquet",
        )
    # Split all training videos, not only those with a window of this stage's length: SFT and
    # GRL (same seed) then hold out the same videos, so GRL never validates on SFT's data.
    all_ids = sorted(v.video_id for v in videos)
    train_all, val_all = split_train_val(all_ids, val_fraction, seed)
    has_window = set(with_windows)
    train_ids = [v for v in train_all if v in has_window]
    val_ids = [v for v in val_all if v in has_window]
    if not train_ids:
        raise DataError(
            store.root,
            None,
            f"after holding out {len(val_all)} of {len(all_ids)} training videos for "
            "validation, no training video has a whole window; lower --val-fraction",
        )
    val_set = set(val_ids)
    train_w = [w for w in kept if w.video_id not in val_set]
    val_w = [w for w in kept if w.video_id in val_set]
    keys = sorted({k for w in kept for k in w.observation_keys()})
    feats = store.lookup(keys)
    return TrainingData(
        train=build_window_set(feats, keys, train_w, length),
        val=build_window_set(feats, keys, val_w, length),
        train_videos=train_ids,
        val_videos=val_ids,
        dropped_windows=int(dropped),
        dropped_videos=dropped_videos,
    )


def sft_windows(window: int):
    """Video -> its whole step sequence cut into ``window``-step windows (shorter videos: one)."""
    return lambda video: video_windows(video, window)


def grl_windows(min_horizon: int, horizon: int):
    """Video -> all its episodes of horizon ``min_horizon..horizon``."""

    def make(video: Video) -> list[Episode]:
        return [w for h in range(min_horizon, horizon + 1) for w in video_windows(video, h, True)]

    return make
