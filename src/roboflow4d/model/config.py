"""World-model configuration and its named presets.

``cpu-tiny`` (the default) builds small DINOv2 / SigLIP encoders from ``transformers`` configs and trains
from scratch on a CPU. ``paper`` is the published model: DINOv2-base + SigLIP-base-patch16-224, width 768,
10 FlowDiT blocks, 12 heads, K = 20, N = 100 (~0.76B parameters).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from roboflow4d.config import config_from_dict
from roboflow4d.errors import RoboFlow4DError

FLOW_SPACES = ("world", "camera")  # what the FlowDiT denoises: see model/flow_space.py


@dataclass(frozen=True)
class EncoderSize:
    """A transformer encoder built from a config when no pretrained weights are given."""

    hidden: int = 64
    layers: int = 2
    heads: int = 4
    patch: int = 8
    mlp_ratio: int = 2


@dataclass(frozen=True)
class DiffusionConfig:
    train_timesteps: int = 100
    beta_schedule: str = "linear"  # any diffusers beta_schedule
    beta_start: float = 1e-4
    beta_end: float = 0.1
    sampler: str = "ddim"  # "ddim" or "dpm" (DPM-Solver++)
    sample_steps: int = 10
    # "trailing": the first sampling step starts at the last training timestep (pure noise), which few-step
    # sampling needs; "leading" (diffusers' old default) starts lower and is much worse at 1-2 steps
    timestep_spacing: str = "trailing"
    # training timesteps are drawn uniformly from [train_t_min * train_timesteps, train_timesteps): a sampler
    # of few steps only ever evaluates the network at high noise, where the condition decides the flow
    train_t_min: float = 0.0
    cfg_scale: float = 0.0  # w in (1 + w) v_c - w v_uncond; 0 disables guidance
    p_uncond: float = 0.1  # condition dropout in training
    lambda_smooth: float = 1e-3
    lambda_align: float = 0.5
    charbonnier_eps: float = 1e-3
    # the loss weight of a point at a keyframe where the camera does not see it. 0 (the paper): a tracker's
    # hidden points are unreliable, so they are ignored; simulator tracks are exact hidden or not, and
    # horizon_l2 counts every point, so 1 trains on all of them
    hidden_weight: float = 0.0
    # an auxiliary head reads the condition (before any dropout) and predicts the goal: the mean of the
    # points at the last keyframe, in the network's normalised space. It gives the encoders (the table
    # keypoints above all) a direct signal from the start of training, when the DiT's zero-initialised
    # gates still hide the condition; 0: no head (the paper)
    lambda_goal: float = 0.0
    # with goal_from_keypoints, the goal loss also counts this much of the pointer's spread: the mean, under
    # its softmax, of the squared distance of the keypoints it points at from the point they average to.
    # 1 makes the goal loss, for the pointer, its expected squared error over the keypoints, so that it
    # chooses the one nearest the goal, which the goal loss then moves alone (the keypoints get no gradient
    # from the spread: see model/keypoints.py pointer_spread); 0: the error of the average alone (a mixture of
    # keypoints and the offset can then stand in for any keypoint's height)
    goal_spread: float = 0.0
    # with goal_from_keypoints, > 0 replaces the goal's error by an assignment (EM on a mixture of Gaussians
    # of this many metres, one per keypoint plus the offset, weighted by the pointer): each goal pulls only
    # the keypoints that answer for it, so the one that does must itself be at the goal, its height too,
    # and the pointer learns by cross-entropy which keypoint answers (see model/keypoints.py
    # goal_assignment_loss); 0: the error of the pointer's average (the goal the FlowDiT is given either way)
    goal_assign_sigma: float = 0.0
    # with goal_from_keypoints, the share of training samples whose FlowDiT is given the true goal (the mean
    # of the points at the last keyframe) in place of the goal read from the keypoints (which the goal loss
    # still trains): a FlowDiT trained on read goals learns to trust them only as far as they are right,
    # one trained on true goals follows the goal it is given; 0: always the goal read
    goal_teacher_forcing: float = 0.0
    # with goal_teacher_forcing, > 0 moves each forced goal toward the goal read by a share of the reading's
    # own error drawn uniformly in [0, this] (no gradient into the reading): the FlowDiT learns how far to
    # trust a goal that can be off, and to lean on what it sees where the goal is likely off (say the
    # gripper is already near where it is going); 0: the true goal exactly
    goal_teacher_error: float = 0.0
    # with goal_reader, the weight of the cross-entropy between its map's softmax and the goal's pixel (the
    # mean of the points at the last keyframe, projected into the frame it reads)
    lambda_goal_pixel: float = 0.1
    # with goal_reader, > 0 trains its glimpse head's height by the height's own error: this weight times
    # the squared error of the read goal's height, in units of 10 cm (the goal's own loss already counts
    # it), and the goal's x and y, which move along the ray with the height whenever the pixel is off,
    # no longer train the height (only the map); 0: the goal's 3D error trains the height alone
    lambda_goal_height: float = 0.0
    # with goal_reader, trained on goal views (train-flow --goal-views), the weight of the reader's own
    # losses on them (its map's cross-entropy and its height's or goal's error, each with its own weight as
    # above) against those on the samples' own frames
    lambda_goal_views: float = 1.0

    def __post_init__(self) -> None:
        if self.lambda_goal < 0:
            raise RoboFlow4DError(f"lambda_goal must be >= 0, got {self.lambda_goal}")
        if self.goal_spread < 0:
            raise RoboFlow4DError(f"goal_spread must be >= 0, got {self.goal_spread}")
        if self.goal_assign_sigma < 0:
            raise RoboFlow4DError(f"goal_assign_sigma must be >= 0 (metres; 0: off), got {self.goal_assign_sigma}")
        if self.lambda_goal_pixel < 0:
            raise RoboFlow4DError(f"lambda_goal_pixel must be >= 0, got {self.lambda_goal_pixel}")
        if self.lambda_goal_height < 0:
            raise RoboFlow4DError(f"lambda_goal_height must be >= 0, got {self.lambda_goal_height}")
        if self.lambda_goal_views < 0:
            raise RoboFlow4DError(f"lambda_goal_views must be >= 0, got {self.lambda_goal_views}")
        if not 0.0 <= self.goal_teacher_forcing <= 1.0:
            raise RoboFlow4DError(f"goal_teacher_forcing must be in [0, 1], got {self.goal_teacher_forcing}")
        if self.goal_teacher_error < 0:
            raise RoboFlow4DError(f"goal_teacher_error must be >= 0, got {self.goal_teacher_error}")
        if self.goal_teacher_error and not self.goal_teacher_forcing:
            raise RoboFlow4DError("goal_teacher_error moves the goals goal_teacher_forcing gives: set "
                                  "goal_teacher_forcing > 0 too")
        if self.goal_assign_sigma and self.goal_spread:
            raise RoboFlow4DError("goal_assign_sigma replaces the goal's error that goal_spread adds to: set one "
                                  "of them, not both")
        if not 0.0 <= self.hidden_weight <= 1.0:
            raise RoboFlow4DError(f"hidden_weight must be in [0, 1], got {self.hidden_weight}")
        if self.timestep_spacing not in ("leading", "trailing", "linspace"):
            raise RoboFlow4DError("timestep_spacing must be leading, trailing or linspace, "
                                  f"got {self.timestep_spacing!r}")
        if self.sampler not in ("ddim", "dpm"):
            raise RoboFlow4DError(f"sampler must be 'ddim' or 'dpm', got {self.sampler!r}")
        if not 1 <= self.sample_steps <= self.train_timesteps:
            raise RoboFlow4DError(f"sample_steps must be in [1, {self.train_timesteps}], got {self.sample_steps}")
        if not 0.0 <= self.train_t_min < 1.0:
            raise RoboFlow4DError(f"train_t_min must be in [0, 1), got {self.train_t_min}")
        if not 0.0 <= self.p_uncond < 1.0:
            raise RoboFlow4DError(f"p_uncond must be in [0, 1), got {self.p_uncond}")


@dataclass(frozen=True)
class ModelConfig:
    dim: int = 64  # C
    depth: int = 4  # FlowDiT blocks
    heads: int = 4
    mlp_ratio: int = 4
    num_points: int = 32  # N
    num_keyframes: int = 10  # K
    history: int = 2  # n
    # the oldest of the n frames is the episode's first (set from the flow file, make-flows --first-frame)
    history_first_frame: bool = False
    image_size: int = 64  # images are resized to this before the encoders
    num_local: int = 16  # context tokens L (the FlowDiT's cross-attention memory)
    num_3d_queries: int = 8
    resampler_blocks: int = 2
    teacher_dim: int = 64
    text_max_length: int = 32
    text_vocab_size: int = 258  # the byte tokenizer's; a pretrained SigLIP brings its own (32000 for base)
    vision: EncoderSize = field(default_factory=EncoderSize)  # DINOv2 (local patch tokens)
    siglip: EncoderSize = field(default_factory=EncoderSize)  # SigLIP (global image and text)
    vision_weights: str | None = None  # DINOv2 hub id or local folder; None: built from `vision`
    text_weights: str | None = None  # SigLIP hub id or local folder (text tower and global image tower)
    freeze_encoders: bool = False
    use_context_tokens: bool = True  # ablation switches
    use_query_points: bool = True
    use_alignment: bool = True
    # Options added after the first release default to off, so that a saved config without them rebuilds
    # the model it was saved from; the presets turn them on.
    point_fourier_bands: int = 0  # Fourier features of the query points' coordinates; 0: raw coordinates
    point_image_features: bool = False  # add the start frame's patch features sampled at each query point
    point_stats: bool = False  # give each query point the set's centroid and spread too
    # side, in input pixels, of the patch of the start frame's own pixels (before any resizing) that each
    # query point also sees, centred on it; 0: none
    point_crop: int = 0
    point_drop_prob: float = 0.3  # training: drop the query points so one model serves with and without
    # "world": the network denoises 3D positions (the paper); "camera": (pixel offset from the query point,
    # log depth) in the start camera, mapped back to the world for the plan (see model/flow_space.py)
    flow_space: str = "world"
    # the FlowDiT also cross-attends to the start frame's patch tokens with their image positions
    patch_memory: bool = False
    # K spatial soft-argmax keypoints of the start frame, lifted along their camera rays to the plane
    # z = keypoint_plane_z (metres, world), given to the FlowDiT (see model/keypoints.py); 0: none
    table_keypoints: int = 0
    keypoint_plane_z: float = 0.02
    # side in pixels of the start frame the keypoint net sees (the frame as given, resized); 0: image_size.
    # A 4 cm cube is about 2 pixels wide at 64x64 in the ManiSkill tasks' 128x128 views
    keypoint_image_size: int = 0
    # each keypoint also reads its height above keypoint_plane_z from the image, and is lifted to it
    keypoint_heights: bool = False
    # side in pixels of each keypoint's glimpse: the keypoint frame's pixels centred on it, from which an
    # MLP reads its height above keypoint_plane_z (added to keypoint_heights' when both are on). A glimpse
    # as wide as an object sees its whole outline, and so its apparent size; 0: none
    keypoint_glimpse: int = 0
    # the glimpse MLP also reads the areas of this many learned masks of each glimpse: a per-pixel classifier
    # of colour, summed over the glimpse's pixels. An object of known size that a mask covers looks as wide
    # as the square root of its area, which tells its distance (see model/keypoints.py); 0: none
    keypoint_glimpse_masks: int = 0
    # the keypoint net also finds K keypoints in the oldest history frame, lifted with the start frame's
    # (fixed) camera. With flows made by `make-flows --first-frame` that is the episode's first frame, which
    # shows what the arm or a carried object hides later (PickCube's goal sphere)
    keypoint_oldest_frame: bool = False
    # the goal is read from the keypoints: a head points at them (a softmax over the K keypoints, plus an
    # offset) from the condition, and the goal it gives is a token of the FlowDiT's memory and a term of
    # its condition; diffusion.lambda_goal trains it (see model/keypoints.py)
    goal_from_keypoints: bool = False
    # with goal_from_keypoints, the goal is read by its own head instead of a pointer at the keypoints (see
    # model/goal_reader.py): a map over the keypoint net's features of the last frame it reads, modulated by
    # the condition, trained by cross-entropy to the goal's pixel (diffusion.lambda_goal_pixel), and a
    # glimpse (keypoint_glimpse) there that reads the goal's height, trained by the goal loss
    goal_reader: bool = False
    # the frame the goal reader reads: "start", or "oldest", the oldest history frame (with flows made by
    # `make-flows --first-frame` the episode's first, which shows PickCube's goal sphere where the arm hides
    # it later), or "both": one map over the cells of the two, so that it finds the goal in whichever shows
    # it (PickCube's arm at rest hides the sphere in a third of first frames; measured worse), or "either": a
    # reader of each and a gate that chooses between them by how sure their maps are (model/frame_choice.py;
    # measured worse too); "oldest" may fall back on the start frame in planning (goal_reader_fallback_peak);
    # the keypoint net's features of the oldest are computed for the reader if it reads no keypoints there
    goal_reader_frame: str = "start"
    # with goal_reader, where the gripper's points end relative to what the reader finds, metres, world frame:
    # its map and glimpse are trained on the goal minus this offset (the point the tool centre goes to, on
    # PickCube the cube or the goal sphere, a thing the camera sees; scripts/goal_offset.py measures it for
    # a robot's gripper points), and the goal is the point they read plus it; zero: the goal itself
    goal_reader_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # with goal_reader, its glimpse head also reads the condition (which atomic task this is, and so which
    # object it measures: a cube on the table or a sphere in mid-air); off: the glimpse and its pixel alone
    goal_reader_height_context: bool = False
    # with goal_reader, > 0 makes its map this many maps of the frame alone, mixed by weights the condition
    # chooses (a softmax over them), instead of one map that the condition modulates: the condition can
    # then only choose what to look for (a reach's cube, a carry's sphere), so every sample of one atomic
    # task of one episode reads the same frame in the same way; 0: one map, modulated (FiLM) by the condition
    goal_reader_maps: int = 0
    # with goal_reader, in training its glimpse is taken this many pixels (of the frame it reads) at most from
    # where it would be (see goal_reader_glimpse_at_goal), uniformly in x and y, so that the glimpse head
    # sees each of the few scenes from many places and reads the goal's height from what is there instead
    # of learning each scene's by heart; 0: not moved (planning never moves it)
    goal_reader_glimpse_jitter: float = 0.0
    # with goal_reader, in training its glimpse is taken at the goal's own pixel (the one its map is trained
    # toward) instead of the map's expected pixel, which is off and moves while the map learns, so that
    # the glimpse head learns the height from glimpses of the goal; planning takes it at the expected pixel
    goal_reader_glimpse_at_goal: bool = False
    # with goal_reader, > 0: the pixel it finds is its map's expected pixel within this many cells of the
    # map's most probable cell (the map renormalised there) instead of the whole map's, so that mass
    # elsewhere (on a carry, what is left on the cube) does not pull the pixel off the goal, nor the glimpse
    # taken there; it changes no weights, so a trained model may be read either way; 0: the whole map's
    goal_reader_peak: int = 0
    # with goal_reader, > 0: in planning (eval mode) its height is the mean of the heights read from nine
    # glimpses, at the pixel and this many pixels (of the frame it reads) from it in x, in y or in both, so
    # that a head trained on jittered glimpses (goal_reader_glimpse_jitter) is read about where it was
    # trained rather than at one place; like goal_reader_peak it changes no weights; 0: one glimpse
    goal_reader_glimpse_spread: float = 0.0
    # with goal_reader_frame="oldest", > 0: in planning (eval mode) the same reader reads the start frame
    # too, and where the oldest frame's map is flat (its largest cell's probability below this) and the
    # start frame's map is more peaked, the goal is the start frame's reading (model/frame_choice.py): on
    # PickCube the arm at rest hides the goal sphere in a third of first frames, and a map that does not
    # find the sphere is flat; like goal_reader_peak it changes no weights; 0: the oldest frame alone
    goal_reader_fallback_peak: float = 0.0
    # with goal_reader_frame="oldest" and diffusion.lambda_goal_height, a second glimpse head reads the
    # height of the goal found in the start frame (for goal_reader_fallback_peak), trained on the start
    # frame's glimpses at the goal's pixel (moved as the reader's are) by that weight times its squared
    # height error: the reader's own head, trained on the oldest frame, misreads the start frame's height.
    # It reads pixels, not the keypoint net's features, so its loss reaches it alone
    goal_reader_start_height: bool = False
    # with goal_reader_start_height, > 0: that head's glimpse is this many pixels wide (of the frame the
    # reader reads), so that it sees past the gripper and cube beside the goal (21 measured no better on
    # PickCube than 15); 0: keypoint_glimpse
    goal_reader_start_glimpse: int = 0
    # with goal_reader_start_height and goal views (train-flow --goal-views), that head is trained on the
    # views too, at the view's goal, by the same weight: a flow file shows one goal sphere per episode, the
    # views many more heights of it
    goal_reader_start_views: bool = False
    # training only: each sample's losses (the validation losses too) see a random subset of this many of
    # its N points, drawn anew every step; the FlowDiT attends across points, so a step's cost falls with
    # it. Planning still predicts all N. 0 (or >= N): every point
    train_points: int = 0
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        if self.dim % self.heads:
            raise RoboFlow4DError(f"dim {self.dim} must be divisible by heads {self.heads}")
        if self.image_size % self.vision.patch or self.image_size % self.siglip.patch:
            raise RoboFlow4DError(f"image_size {self.image_size} must be a multiple of the encoder patch sizes")
        if self.flow_space not in FLOW_SPACES:
            raise RoboFlow4DError(f"flow_space must be one of {', '.join(FLOW_SPACES)}, got {self.flow_space!r}")
        if self.table_keypoints < 0:
            raise RoboFlow4DError(f"table_keypoints must be >= 0, got {self.table_keypoints}")
        if self.table_keypoints and self.flow_space != "world":
            raise RoboFlow4DError("table_keypoints needs flow_space 'world' (its points are normalised like "
                                  "world positions)")
        if self.keypoint_image_size < 0:
            raise RoboFlow4DError(f"keypoint_image_size must be >= 0, got {self.keypoint_image_size}")
        if self.keypoint_glimpse < 0 or (self.keypoint_glimpse and not self.table_keypoints):
            raise RoboFlow4DError(f"keypoint_glimpse must be >= 0 and needs table_keypoints > 0, got "
                                  f"keypoint_glimpse={self.keypoint_glimpse}, table_keypoints={self.table_keypoints}")
        if self.keypoint_oldest_frame and not (self.table_keypoints and self.history >= 2):
            raise RoboFlow4DError(f"keypoint_oldest_frame needs table_keypoints > 0 and history >= 2, got "
                                  f"table_keypoints={self.table_keypoints}, history={self.history}")
        if self.keypoint_glimpse_masks < 0 or (self.keypoint_glimpse_masks and not self.keypoint_glimpse):
            raise RoboFlow4DError(f"keypoint_glimpse_masks must be >= 0 and needs keypoint_glimpse > 0, got "
                                  f"keypoint_glimpse_masks={self.keypoint_glimpse_masks}, "
                                  f"keypoint_glimpse={self.keypoint_glimpse}")
        if self.train_points < 0:
            raise RoboFlow4DError(f"train_points must be >= 0 (0: every point), got {self.train_points}")
        if self.goal_from_keypoints and not (self.table_keypoints and self.diffusion.lambda_goal > 0):
            raise RoboFlow4DError("goal_from_keypoints needs table_keypoints > 0 and diffusion.lambda_goal > 0 "
                                  "(the goal loss is what trains it)")
        keypoint_goal_options = {  # the diffusion options that act on the goal read from the keypoints
            "goal_spread": "weighs the spread of the keypoints the goal is read from",
            "goal_teacher_forcing": "gives the FlowDiT the true goal in place of the one read from the keypoints",
            "goal_assign_sigma": "assigns each goal to the keypoints the goal is read from",
        }
        for name, what in keypoint_goal_options.items():
            if getattr(self.diffusion, name) and not self.goal_from_keypoints:
                raise RoboFlow4DError(f"diffusion.{name} {what}: it needs goal_from_keypoints=true")
        if self.goal_reader and not (self.goal_from_keypoints and self.keypoint_glimpse):
            raise RoboFlow4DError("goal_reader reads the goal in place of goal_from_keypoints' pointer, with a "
                                  "glimpse: it needs goal_from_keypoints=true and keypoint_glimpse > 0")
        if self.goal_reader_frame not in ("start", "oldest", "both", "either"):
            raise RoboFlow4DError(f"goal_reader_frame must be 'start', 'oldest', 'both' or 'either', got "
                                  f"{self.goal_reader_frame!r}")
        if self.goal_reader_frame != "start" and not (self.goal_reader and self.history >= 2):
            raise RoboFlow4DError(f"goal_reader_frame {self.goal_reader_frame!r} needs goal_reader=true and history "
                                  f">= 2, got "
                                  f"goal_reader={self.goal_reader}, history={self.history}")
        if len(self.goal_reader_offset) != 3 or not all(math.isfinite(x) for x in self.goal_reader_offset):
            raise RoboFlow4DError(f"goal_reader_offset must be three finite numbers (metres), got "
                                  f"{self.goal_reader_offset!r}")
        if any(self.goal_reader_offset) and not self.goal_reader:
            raise RoboFlow4DError("goal_reader_offset is the goal reader's: it needs goal_reader=true")
        if self.goal_reader_maps < 0 or (self.goal_reader_maps and not self.goal_reader):
            raise RoboFlow4DError(f"goal_reader_maps must be >= 0 (0: one map, modulated) and needs "
                                  f"goal_reader=true, got goal_reader_maps={self.goal_reader_maps}, "
                                  f"goal_reader={self.goal_reader}")
        if self.goal_reader_height_context and not self.goal_reader:
            raise RoboFlow4DError("goal_reader_height_context is the goal reader's: it needs goal_reader=true")
        if not (math.isfinite(self.goal_reader_glimpse_jitter) and self.goal_reader_glimpse_jitter >= 0):
            raise RoboFlow4DError(f"goal_reader_glimpse_jitter must be >= 0 (pixels), got "
                                  f"{self.goal_reader_glimpse_jitter}")
        if self.goal_reader_glimpse_jitter and not self.goal_reader:
            raise RoboFlow4DError("goal_reader_glimpse_jitter moves the goal reader's glimpse: it needs "
                                  "goal_reader=true")
        if self.goal_reader_peak < 0 or (self.goal_reader_peak and not self.goal_reader):
            raise RoboFlow4DError(f"goal_reader_peak must be >= 0 (cells of the reader's map; 0: the whole map) "
                                  f"and needs goal_reader=true, got goal_reader_peak={self.goal_reader_peak}, "
                                  f"goal_reader={self.goal_reader}")
        if not (math.isfinite(self.goal_reader_glimpse_spread) and self.goal_reader_glimpse_spread >= 0) or (
                self.goal_reader_glimpse_spread and not self.goal_reader):
            raise RoboFlow4DError(f"goal_reader_glimpse_spread must be >= 0 (pixels) and needs goal_reader=true, got "
                                  f"goal_reader_glimpse_spread={self.goal_reader_glimpse_spread}, "
                                  f"goal_reader={self.goal_reader}")
        if not 0 <= self.goal_reader_fallback_peak < 1 or (
                self.goal_reader_fallback_peak and not (self.goal_reader and self.goal_reader_frame == "oldest")):
            raise RoboFlow4DError(f"goal_reader_fallback_peak must be in [0, 1) (a probability of the map's largest "
                                  f"cell) and needs goal_reader=true with goal_reader_frame='oldest', got "
                                  f"goal_reader_fallback_peak={self.goal_reader_fallback_peak}, goal_reader="
                                  f"{self.goal_reader}, goal_reader_frame={self.goal_reader_frame!r}")
        if self.goal_reader_start_height and not (self.goal_reader and self.goal_reader_frame == "oldest"
                                                   and self.diffusion.lambda_goal_height > 0):
            raise RoboFlow4DError(f"goal_reader_start_height trains a glimpse head of the start frame by the height's "
                                  f"own error: it needs goal_reader=true, goal_reader_frame='oldest' and "
                                  f"diffusion.lambda_goal_height > 0, got goal_reader={self.goal_reader}, "
                                  f"goal_reader_frame={self.goal_reader_frame!r}, diffusion.lambda_goal_height="
                                  f"{self.diffusion.lambda_goal_height}")
        if self.goal_reader_start_glimpse < 0 or (self.goal_reader_start_glimpse and not self.goal_reader_start_height):
            raise RoboFlow4DError(f"goal_reader_start_glimpse must be >= 0 (pixels; 0: keypoint_glimpse) and needs "
                                  f"goal_reader_start_height=true, got goal_reader_start_glimpse="
                                  f"{self.goal_reader_start_glimpse}, goal_reader_start_height="
                                  f"{self.goal_reader_start_height}")
        if self.goal_reader_start_views and not self.goal_reader_start_height:
            raise RoboFlow4DError("goal_reader_start_views trains the start frame's glimpse head on goal views: it "
                                  "needs goal_reader_start_height=true")
        if self.goal_reader_glimpse_at_goal and not self.goal_reader:
            raise RoboFlow4DError("goal_reader_glimpse_at_goal places the goal reader's glimpse: it needs "
                                  "goal_reader=true")
        if self.diffusion.lambda_goal_height and not self.goal_reader:
            raise RoboFlow4DError("diffusion.lambda_goal_height trains the goal reader's height: it needs "
                                  "goal_reader=true")
        for name in ("goal_spread", "goal_assign_sigma"):
            if self.goal_reader and getattr(self.diffusion, name):
                raise RoboFlow4DError(f"diffusion.{name} acts on the pointer at the keypoints, which goal_reader "
                                      "replaces: set one of them, not both")

    @property
    def uses_camera(self) -> bool:
        """Whether the model needs the start frame's camera (it keeps its training camera for when none is
        given): camera-space flows and table keypoints do."""
        return self.flow_space == "camera" or self.table_keypoints > 0

    @property
    def keypoint_count(self) -> int:
        """How many keypoints the model has in all: table_keypoints per frame the keypoint net reads."""
        return self.table_keypoints * self.keypoint_frames

    @property
    def keypoint_frames(self) -> int:
        """How many frames the keypoint net finds keypoints in: the start frame, and the oldest with
        keypoint_oldest_frame."""
        return 2 if self.keypoint_oldest_frame else 1

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        return config_from_dict(cls, data)


PRESETS = {
    # one sampling step (from pure noise, trailing spacing) is both the fastest and, for these small models,
    # the most accurate plan: see docs/results/flow_model.md
    "cpu-tiny": ModelConfig(point_fourier_bands=6, point_image_features=True, point_stats=True,
                            patch_memory=True,
                            diffusion=DiffusionConfig(sample_steps=1, train_t_min=0.9)),
    "paper": ModelConfig(
        dim=768, depth=10, heads=12, num_points=100, num_keyframes=20, history=4, image_size=224,
        num_local=16, num_3d_queries=8, resampler_blocks=3, teacher_dim=2048, text_max_length=64,
        text_vocab_size=32000,
        vision=EncoderSize(hidden=768, layers=12, heads=12, patch=14, mlp_ratio=4),
        siglip=EncoderSize(hidden=768, layers=12, heads=12, patch=16, mlp_ratio=4),
        freeze_encoders=True, point_drop_prob=0.3,
        diffusion=DiffusionConfig(sample_steps=20, cfg_scale=2.0, p_uncond=0.2),
    ),
}


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise RoboFlow4DError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]
