"""Typed configuration: frozen dataclasses, YAML presets and ``key.sub=value`` overrides.

The plumbing is OmegaConf structured configs: the dataclasses below are the schema, a preset
YAML (``configs/NAME.yaml``) and command-line dotlist overrides are merged onto it, and OmegaConf
rejects unknown keys and values of the wrong type with the full key in the message. The result is
converted back into plain frozen dataclass instances, so code never sees OmegaConf objects.

Presets may inherit: a top-level ``_base_: other_preset`` key merges ``other_preset`` first.

This module must not import jax: ``data_pipeline`` (numpy-only) reads its section from here.
Every default of docs/design.md lives here, never as a literal deep inside the code.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, Tuple

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from sfcrp_jax.atomic import write_text
from sfcrp_jax.sim.task_configs import FoldClothConfig, OpenDrawerConfig, PickBowlConfig


class ConfigError(ValueError):
    """A preset or override that does not fit the schema (unknown key, wrong type, bad file,
    value out of range)."""


# ----------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class DataConfig:
    """Dataset location and window sampling shared by the flow and policy loaders."""

    path: str = "runs/sim_demos"  # dataset store directory (zarr v3)
    n_points: int = 4096  # scene cloud size after padding
    horizon: int = 32  # T future frames of flow
    frame_stride: int = 1  # frames between flow steps
    n_queries: int = 64  # Nq training queries per sample
    static_threshold: float = 0.01  # m; trajectory width below this = static
    # SFCr training: probability that a sample's queries are the ones execution asks about
    # instead of the paper's random moving / static mix: the tracks starting in the
    # ``query.box_half_extent`` box around the effector (gripper or hand centre), one per
    # ``query.grid_voxel`` cell, at most n_queries (docs/design.md, "In-box training queries")
    box_query_p: float = 0.0
    tasks: Tuple[str, ...] = ()  # empty = all tasks
    embodiments: Tuple[str, ...] = ("robot", "human")
    # Episodes selected by their index in (task, embodiment) order; "R10+H30" style limits:
    max_robot_episodes: int = -1  # -1 = all
    max_human_episodes: int = -1
    robot_settings: Tuple[int, ...] = ()  # empty = all settings
    human_settings: Tuple[int, ...] = ()
    heldout_robot_episodes: int = 2  # per task, held out for ADE/FDE evaluation
    heldout_settings: Tuple[int, ...] = ()  # 4-fold: hold out every robot episode of these settings
    # Tasks whose settings count as tasks of their own for the max_*_episodes limits above
    # (the paper's Pick Bowl #0-#6: "10 robot demos per task" = per setting).
    setting_tasks: Tuple[str, ...] = ("pick_bowl",)
    batch_size: int = 64
    num_workers: int = 0
    seed: int = 0
    # Store layout (sfcrp_jax/data/store.py):
    chunk_block_frames: int = 16  # frames per chunk of tracks, proprio, action (small per frame)
    compressor: str = "zstd"  # Blosc codec of every stored array: zstd (smaller) or lz4 (faster)
    compression_level: int = 3
    dp3_fps: float = 10.0  # frame rate given to imported DP3 episodes (DP3 zarrs store none)
    # Loaders (sfcrp_jax/data/loader.py):
    target_visible_only: bool = False  # flow targets valid only where the track is visible
    predicted_flow_key: str = ""  # derived-array key of precomputed SFCr flows; "" = ground truth
    read_threads: int = 4  # threads gathering samples in each process
    cache_mib: int = 1024  # per process: decoded tracks/proprio/actions of recent episodes
    prefetch_batches: int = 2  # batches buffered per process
    drop_remainder: bool = True
    # Device-resident frame table (sfcrp_jax/data/frame_table.py): the clouds of the training
    # episodes live on the accelerator once and batches carry frame rows instead of clouds.
    device_frames: str = "auto"  # auto (on when it fits device_frames_max_mib) | on | off
    device_frames_max_mib: int = 4096  # size limit of the table (points + masks) per device
    device_frames_read_frames: int = 32  # frames per store read while building the table
    # threads per process of a frame-row loader: its work holds the GIL (nothing to decode),
    # so more threads only add contention
    device_frames_read_threads: int = 1


@dataclass(frozen=True)
class SFCrConfig:
    """Scene-flow Transformer (docs/design.md, "SFCr")."""

    n_groups: int = 256  # G FPS centres
    group_size: int = 32  # K neighbours per group
    pointnet_dims: Tuple[int, ...] = (64, 128, 256)
    in_channels: int = 7  # xyz, rgb, seg flag
    d_model: int = 256
    n_heads: int = 8
    n_layers: int = 6
    mlp_ratio: int = 4
    horizon: int = 32
    n_tasks: int = 16
    seg_recolour: bool = True  # recolour robot/hand points (1,0,1); off for "w/o SG"
    group_drop_p: float = 0.5  # drop mostly-robot/hand group tokens in training; 0 for "w/o SG"
    robot_group_fraction: float = 0.5  # a group is "mostly robot/hand" above this fraction
    # Spatial encoder of group centres and query starts: 0 = the paper's MLP of xyz; F > 0 =
    # MLP of xyz and its sin/cos at F octave wavelengths pos_max_wavelength / 2**k (m)
    pos_freqs: int = 0
    pos_max_wavelength: float = 2.0
    # metres per unit of the head's output (target normalisation): the freshly initialised
    # head outputs O(1) units, so at 1.0 it starts with offsets of tens of centimetres, far
    # above the few centimetres the scene moves
    offset_scale: float = 1.0
    # training loss of the offsets: "l1" (the paper's) | "l2" (squared error in offset_scale
    # units). Most queries are static, and L1's median pulls every prediction to no motion
    loss: str = "l1"
    bf16: bool = False  # bfloat16 matmuls
    # kNN grouping algorithm: "auto" (the backend's fastest, geometry.default_knn_method) or a
    # geometry.KNN_METHODS name; all give identical groups
    knn_method: str = "auto"
    # With data.device_frames: FPS + kNN of every frame-table cloud once at the start of
    # training (the indices depend on xyz and mask only), not in every step.
    precompute_groups: bool = True
    # Decoder attention: "flax" (nn.dot_product_attention, einsum + fp32 softmax), "xla" or
    # "cudnn" (jax.nn.dot_product_attention; cudnn = fused flash attention, GPU + bf16 only).
    attention_impl: str = "flax"


@dataclass(frozen=True)
class QueryConfig:
    """Execution-time flow queries: grid-sampled from the box crop around the gripper."""

    box_half_extent: float = 0.12  # m
    grid_voxel: float = 0.02  # m
    max_queries: int = 128


@dataclass(frozen=True)
class FCrPConfig:
    """Flow- and cropped-point-cloud-conditioned policy (docs/design.md, "FCrP")."""

    crop_half_extent: float = 0.12  # m
    n_crop_points: int = 512
    horizon: int = 48  # H actions denoised from s_f
    n_action: int = 8  # executed per re-plan
    max_offset: int = 32  # t - f < max_offset in training
    action_dim: int = 4
    down_dims: Tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8  # GroupNorm groups
    step_embed_dim: int = 128
    point_dims: Tuple[int, ...] = (64, 128, 256)
    point_out_dim: int = 64
    proprio_dim: int = 64
    flow_dim: int = 128
    use_point_cloud: bool = True  # False = "w/o PC"
    use_flow: bool = True  # False for the DP3 baseline
    use_predicted_flow: bool = True  # PF; False = ground-truth flow ("w/o PF")
    mask_point_cloud_p: float = 0.5  # MP; 0 = "w/o MP"
    local_frame: bool = True  # False for the DP3 baseline (world frame, full scene)
    n_obs_states: int = 3  # 3 = (s_f, s_t-1, s_t); 2 = DP3's (s_t-1, s_t)
    use_exec_mask: bool = True  # execution-mask input channel (off for DP3)
    fixed_offset: int = -1  # t - f; -1 = uniform in [0, max_offset); DP3 baseline: 1 (f = t-1)
    crop_method: str = "random"  # subsampling inside the box: random | fps | first
    # world frame (local_frame=false) only: points at or below this height (m) are left out
    # before subsampling, as DP3 crops the table and floor away (the DP3 baseline sets it from
    # main.dp3_min_z); -inf keeps the whole scene
    scene_min_z: float = float("-inf")
    # training: actions past a demo's end repeat its last one (hold still, the gripper command
    # kept) and are learned, as diffusion_policy / DP3 pad their sequences, so that a policy
    # evaluated for a whole episode stays put after the task; true: left out of the loss
    # (before: the policy never learned what to do once the demo ended)
    mask_past_end: bool = False
    flow_every: int = 16  # deploy: re-predict the flow every this many steps
    skip_near_grasp: bool = True  # deploy: keep the old flow when the plan closes the gripper
    skip_window: int = 8  # ... within this many next steps
    # deploy, batched agent: environments whose flows SFCr predicts at once (lax.map over
    # chunks; 0 = all E in one vmap; E <= flow_chunk is one vmap either way). Bounds SFCr's
    # (E, groups, neighbours, C) activations: at E = 4096 and the design's sizes one vmap asks
    # for a 32 GiB buffer, which an 80 GB card's GEMM autotuner cannot fit
    flow_chunk: int = 1024
    gripper_closed_above: float = 0.5  # gripper command above this = closed
    normalizer_range_eps: float = 1e-4  # limits normaliser: narrower ranges are not scaled
    normalizer_samples: int = 4096  # training samples the limits are fitted on (-1 = one epoch)
    flow_id: str = ""  # PF: id of the stored predicted flows (the SFCr checkpoint id)
    # what the action xyz is measured from: "none" = the s_f gripper (the paper); "flow" = the
    # s_f gripper moved along the flow's effector trajectory (``policy_obs.flow_anchor``), so the
    # network learns a correction to following the flow (docs/design.md, "Flow-anchored actions")
    action_anchor: str = "none"
    bf16: bool = False


@dataclass(frozen=True)
class InferConfig:
    """How a trained policy is computed when it acts (``sfcrp_jax/infer/``), never what: the
    same params and, up to float rounding, the same actions. The defaults are the batch-1
    choices measured on an H100 (docs/design.md, "Deploying at batch 1"). The deployed agent
    (``SFCrPAgent``) uses this section; training always runs the flax module, and acting at
    large batch (training evaluation, the batched closed-loop evaluator) uses
    ``sfcrp_jax.infer.MODULE`` (the flax module, faster than packed from batch ~256 up)."""

    # the UNet inside the sampler: "packed" (infer/unet_packed.py: weights repacked once at
    # deploy time, one GEMM + one fused epilogue per conv block) | "module" (the flax module)
    unet: str = "packed"
    # GroupNorm -> Mish -> FiLM/residual: "pallas" (one kernel per conv block with unet=packed,
    # per norm with unet=module; Triton on GPU, Pallas' interpreter elsewhere; power-of-two
    # lengths / group sizes, others take the jnp path) | "xla" (jnp, XLA fuses)
    norm_impl: str = "pallas"
    # unet=module: the convolutions, "matmul" (im2col + one matmul per conv) | "xla" (lax conv,
    # cuDNN on GPU) | "shift" (one GEMM batched over the taps, shifted sum; nn/conv1d.py)
    conv_impl: str = "matmul"
    # every block's FiLM scale/bias for all inference steps before the DDIM loop (one matmul
    # per block, not one per step); false: inside each step
    film_precompute: bool = True
    # unet=packed: the K split (1, 2, 4, 8) of the widest convs' GEMMs (Cin >= 2048) at batch-1
    # sizes (<= 64 rows), their partials added by the epilogue instead of XLA's own split-K
    # reduction kernel (infer/unet_packed.conv_split); 1: XLA decides
    packed_split_k: int = 2
    # unet=packed, norm_impl=pallas: Triton warps per program of the conv epilogues (1-16)
    epilogue_warps: int = 8
    # XLA command buffers (CUDA graphs) of the jitted act function and the deployed agent step:
    # "xla" (XLA's default set) | "off" | "all" (+ the DDIM while loop and conds)
    command_buffers: str = "xla"
    # XLA's search over Triton GEMM tilings of the same functions: "default" | "exhaustive"
    # (every tiling timed: minutes more compile at DP3 dims, for a few % less GPU time)
    gemm_search: str = "default"


@dataclass(frozen=True)
class DiffusionConfig:
    """Noise schedule and sampler, named as diffusers' schedulers name them."""

    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 2e-2
    prediction_type: str = "sample"  # "sample" or "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    num_inference_steps: int = 10
    sampler: str = "ddim"  # "ddim" or "ddpm"
    eta: float = 0.0
    set_alpha_to_one: bool = True
    timestep_spacing: str = "leading"
    scan_unroll: int = 1  # lax.scan unroll of the sampler loop (num_inference_steps = no loop)
    step_inputs: str = "slice"  # "slice" | "select": how a step reads its row (diffusion.sample)
    # "sequential" | "picard": the S steps one after another, or solved by Picard sweeps of
    # all S steps in one batched denoiser call each (diffusion.picard_sample; batch-1 latency)
    solver: str = "sequential"
    picard_tol: float = 0.0  # stop once no step's input moves more than this in a sweep
    picard_iters: int = 0  # most sweeps (0 = num_inference_steps: the sequential result)


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    weight_decay: float = 1e-6
    b1: float = 0.95
    b2: float = 0.999
    warmup_steps: int = 500
    grad_clip: float = 1.0
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999


@dataclass(frozen=True)
class TrainConfig:
    """One training run: steps, logging, evaluation and checkpoint cadence."""

    steps: int = 20000
    log_every: int = 50
    eval_every: int = 1000
    ckpt_every: int = 1000
    keep_checkpoints: int = 3
    async_checkpoint: bool = True  # orbax saves in a background thread
    seed: int = 0
    workdir: str = "runs/train"
    ema: bool = False  # keep an EMA of the params (OptimConfig.ema_*); used for evaluation
    eval_samples: int = 64  # held-out samples per evaluation
    eval_tracks: int = 1024  # flow model: tracks kept per held-out window (queries drawn on device)
    plot_samples: int = 4  # samples drawn in each evaluation plot
    progress: bool = True  # tqdm bar
    optim: OptimConfig = field(default_factory=OptimConfig)


@dataclass(frozen=True)
class CameraConfig:
    """Fixed third-person pinhole camera for the MJX scenes (metres, degrees)."""

    width: int = 64
    height: int = 48
    fovy: float = 45.0
    pos: Tuple[float, float, float] = (1.0, 0.0, 0.65)  # frames the Pick Bowl table area
    lookat: Tuple[float, float, float] = (0.45, 0.0, 0.08)
    depth_noise: float = 0.0  # m, std of additive depth noise
    max_depth: float = 3.0
    workspace_min: Tuple[float, float, float] = (-0.1, -0.5, -0.02)
    workspace_max: Tuple[float, float, float] = (1.0, 0.5, 0.6)
    voxel_size: float = 0.005
    # MuJoCo geom groups the rays see (1 = on), as mjvOption.geomgroup: 0-2 scene, 3 the
    # robot/hand (scene.EFFECTOR_GROUP); invisible helper geoms go in 4-5 and cost no ray tests.
    geomgroup: Tuple[int, int, int, int, int, int] = (1, 1, 1, 1, 0, 0)
    # Ground-truth tracks: a carried point is visible when the ray towards it hits its own body
    # within this depth tolerance (m); tracks are sampled evenly at this many query frames.
    visibility_tol: float = 0.01
    n_query_frames: int = 4
    render_chunk: int = 0  # environments rendered at once by render_batch (0 = whole batch)


@dataclass(frozen=True)
class ExpertConfig:
    """Scripted-expert noise and speed (one section per embodiment, see ``SimConfig``)."""

    speed: float = 0.2  # m/s nominal end-effector speed between waypoints
    speed_jitter: float = 0.15  # relative; per-episode speed factor in [1-j, 1+j]
    approach_noise: float = 0.004  # m, uniform half-range added to grasp/place waypoints
    hover_noise: float = 0.02  # m, uniform half-range added to the hover (pre-grasp) waypoints
    pause_max: float = 0.3  # s, random extra dwell added to each waypoint
    close_time: float = 0.6  # s the gripper dwells while closing / opening
    min_segment: float = 0.4  # s, shortest move between two waypoints
    profile: str = "cosine"  # time profile of a move: "cosine" (robot) or "minjerk" (human)
    arc_height: float = 0.0  # m, sideways bulge of the transport move (human hands curve)
    grasp_height_offset: float = 0.0  # m added to the grasp height (tests: too high = no lift)


@dataclass(frozen=True)
class SimConfig:
    """MJX simulation suite: task, settings, episode length and physics."""

    task: str = "pick_bowl"
    settings: Tuple[int, ...] = (0, 1, 2, 3)
    embodiment: str = "robot"
    episodes: int = 10  # kept (successful) episodes per setting written by gen-demos
    max_attempts: int = 4  # gen-demos gives up on a setting after episodes * max_attempts rollouts
    # control steps per rollout (a demo is cut where the expert ends); 0 = each task's own
    # length, sim.<task>.episode_time (sim.tasks.episode_steps resolves it)
    episode_steps: int = 0
    end_margin: int = 5  # control steps kept after the expert's last waypoint
    length_bucket: int = 10  # demo lengths are rounded up to a multiple of this
    # gen-demos job list, each "TASK:EMBODIMENT:SETTINGS:EPISODES" with SETTINGS "0-3", "0,2",
    # "all" or "robot" (the task's robot-demo settings) and EPISODES "10" per setting or "10t"
    # in total over the settings; empty = one job from task/embodiment/settings/episodes
    demo_jobs: Tuple[str, ...] = ()
    substeps: int = 10  # physics steps per control step (control/frame rate = 1/(substeps*timestep))
    timestep: float = 0.01
    solver_iterations: int = 6
    ls_iterations: int = 6
    friction: float = 1.0
    randomisation: float = 0.02  # m, uniform half-range of object placement per setting
    max_speed: float = 0.6  # m/s, mocap target speed clip applied inside step
    effector_min: Tuple[float, float, float] = (0.1, -0.45, 0.005)  # m, action target clip
    effector_max: Tuple[float, float, float] = (0.85, 0.45, 0.4)
    home_noise: float = 0.02  # m, uniform half-range of the effector start position
    lift_height: float = 0.05  # m above the resting height = "lifted" (first stage)
    n_tracks: int = 1024  # ground-truth tracks per episode
    batch_size: int = 64  # environments per jitted rollout
    seed: int = 0
    robot_expert: ExpertConfig = field(default_factory=ExpertConfig)
    human_expert: ExpertConfig = field(default_factory=lambda: ExpertConfig(
        speed=0.26, speed_jitter=0.2, approach_noise=0.006, hover_noise=0.03, pause_max=0.4,
        close_time=0.4, min_segment=0.3, profile="minjerk", arc_height=0.04))
    camera: CameraConfig = field(default_factory=CameraConfig)
    # each task's own settings (sim/task_configs.py, beside the task in sim/tasks/<task>.py)
    pick_bowl: PickBowlConfig = field(default_factory=PickBowlConfig)
    open_drawer: OpenDrawerConfig = field(default_factory=OpenDrawerConfig)
    fold_cloth: FoldClothConfig = field(default_factory=FoldClothConfig)


@dataclass(frozen=True)
class PipelineConfig:
    """Real-data preprocessing (data_pipeline/, numpy + OpenCV only)."""

    workspace_min: Tuple[float, float, float] = (-1.0, -1.0, -0.05)
    workspace_max: Tuple[float, float, float] = (1.0, 1.0, 1.0)
    min_depth: float = 0.1  # m
    max_depth: float = 2.0  # m
    voxel_size: float = 0.005  # m
    n_points: int = 4096
    outlier_removal: bool = False  # needs the open3d extra
    track_grid_stride: int = 8  # px between grid query points
    query_frames: Tuple[int, ...] = (0,)
    lk_window: int = 21
    lk_levels: int = 3
    fb_threshold: float = 1.0  # px, forward-backward consistency
    max_gap: int = 3  # frames of invisibility filled by interpolation
    workers: int = 1  # episodes preprocessed in parallel (processes)
    seed: int = 0  # fixed-size point sampling
    # Robot/hand segmentation: "auto" = imported masks if any, else GrabCut; "masks"; "grabcut"; "none".
    segmenter: str = "auto"
    tag_family: str = "DICT_APRILTAG_36h11"  # OpenCV aruco dictionary of the gripper tag
    tag_id: int = -1  # -1 = any tag
    tag_box_scale: float = 4.0  # GrabCut box side in tag sides
    tag_box_offset: Tuple[float, float] = (0.0, 0.0)  # box centre - tag centre, tag sides (x, y)
    mask_box_margin: float = 0.15  # previous-mask box grown by this fraction per side
    grabcut_iterations: int = 5
    grabcut_context: float = 0.5  # GrabCut crop = box grown by this fraction per side
    outlier_neighbors: int = 20  # open3d statistical outlier removal
    outlier_std_ratio: float = 2.0


@dataclass(frozen=True)
class MainConfig:
    """The one-command main job (``sfcrp main``): demos -> SFCr -> predicted flows -> FCrP."""

    workdir: str = "runs/main"
    progress: bool = True
    predict_batch_size: int = 256  # frames per vmapped SFCr call in predict-flows
    # policies trained on the same demonstrations and SFCr, then evaluated, in this order
    # (sfcrp_jax.methods: ours | dp3 | wo_pc | wo_pf_mp); report.md holds Table II of them
    methods: Tuple[str, ...] = ("ours",)
    dp3_down_dims: Tuple[int, ...] = (512, 1024, 2048)  # DP3's UNet; empty = fcrp.down_dims
    # DP3's workspace crop: its cloud keeps points above this height (m; the simulated table
    # top is the plane z = 0, and a lying cloth's top is at 8 mm)
    dp3_min_z: float = 0.004
    # true: the whole job once per task of sim.demo_jobs (RUN_DIR/<task>/: its own demos, SFCr
    # and policies), merged into one report (sfcrp_jax/per_task_job.py); false: one SFCr and
    # one policy per method over every task
    per_task: bool = False


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation in MJX (``sfcrp eval-policy``, the main job's last stage): trials
    of each (task, setting), batched environments per jitted call, success tables as the paper's."""

    trials: int = 20  # trials per (task, setting), each with its own seed (the paper: 20)
    batch_size: int = 256  # environments per jitted call; more trials run in several calls
    episode_steps: int = -1  # control steps per trial; -1 = sim.episode_steps (0: the task's)
    seed: int = 0
    tasks: Tuple[str, ...] = ()  # empty = the tasks of the robot demo jobs (else sim.task)
    settings: Tuple[int, ...] = ()  # empty = every setting of each task
    record: bool = False  # keep per-step actions and proprio of every trial in the output
    workdir: str = "runs/eval"  # output directory of eval.json
    # when a trial succeeds: "any_step" = the task is solved at some control step (the paper's
    # real-world trials end once the task is done, so what a policy does after it does not
    # count) | "episode_end" = solved after the last step
    success: str = "any_step"
    # m: the effector within this distance of the object's grasp point (Task.grasp_point) is
    # the "reached" phase of the per-phase failure breakdown
    reach_radius: float = 0.02


@dataclass(frozen=True)
class Config:
    """Root config: every command reads the sections it needs."""

    name: str = "default"
    data: DataConfig = field(default_factory=DataConfig)
    sfcr: SFCrConfig = field(default_factory=SFCrConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    fcrp: FCrPConfig = field(default_factory=FCrPConfig)
    infer: InferConfig = field(default_factory=InferConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    flow_train: TrainConfig = field(default_factory=lambda: TrainConfig(workdir="runs/flow"))
    policy_train: TrainConfig = field(  # the policy is evaluated with its EMA params
        default_factory=lambda: TrainConfig(workdir="runs/policy", ema=True))
    sim: SimConfig = field(default_factory=SimConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    main: MainConfig = field(default_factory=MainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# ----------------------------------------------------------------------------- loading
def configs_dir() -> Path:
    """Directory of YAML presets: ``$SFCRP_CONFIGS`` or the repository's ``configs/``."""
    env = os.environ.get("SFCRP_CONFIGS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "configs"


def list_presets() -> list[str]:
    return sorted(p.stem for p in configs_dir().glob("*.yaml"))


def _preset_path(preset: str) -> Path:
    p = Path(preset)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return p
    cand = configs_dir() / f"{preset}.yaml"
    if not cand.exists():
        raise ConfigError(
            f"unknown preset {preset!r}: no file {cand} (known presets: {', '.join(list_presets())})"
        )
    return cand


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> list[dict]:
    """The chain of YAML mappings to merge, base first."""
    if path in seen:
        raise ConfigError(f"preset inheritance loop: {' -> '.join(map(str, seen + (path,)))}")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a preset must be a mapping, got {type(raw).__name__}")
    base = raw.pop("_base_", None)
    chain = _read_yaml(_preset_path(str(base)), seen + (path,)) if base else []
    return chain + [upgrade_keys(raw)]


# Keys that moved since run directories were first written: a YAML file (a preset or a run's
# saved config.yaml) with an old key reads as the new one, and removed keys are dropped, so
# old runs still load. Command-line overrides get no such help: an old key there is an error.
MOVED_KEYS = {f"fcrp.{k}": f"infer.{k}" for k in (
    "conv_impl", "norm_impl", "film_precompute", "packed_split_k", "epilogue_warps",
    "command_buffers", "gemm_search")}
MOVED_KEYS["fcrp.unet_infer"] = "infer.unet"
MOVED_KEYS["sim.bowl_episode_time"] = "sim.pick_bowl.episode_time"
MOVED_KEYS.update({f"sim.drawer_{f.name}": f"sim.open_drawer.{f.name}"
                   for f in dataclasses.fields(OpenDrawerConfig)})
MOVED_KEYS.update({f"sim.cloth_{f.name}": f"sim.fold_cloth.{f.name}"
                   for f in dataclasses.fields(FoldClothConfig)})
REMOVED_KEYS = tuple(f"fcrp.{k}" for k in ("stream_programs", "stream_cols", "stream_stages",
                                            "persist_per_sm", "persist_warps"))


def upgrade_keys(raw: dict) -> dict:
    """A preset mapping with ``MOVED_KEYS`` moved and ``REMOVED_KEYS`` dropped (a copy; a
    value already at the new key wins)."""
    def copy(d):
        return {k: copy(v) if isinstance(v, dict) else v for k, v in d.items()}

    out = copy(raw)
    for old in REMOVED_KEYS + tuple(MOVED_KEYS):
        *path, leaf = old.split(".")
        section = out
        for part in path:
            section = section.get(part) if isinstance(section, dict) else None
        if not isinstance(section, dict) or leaf not in section:
            continue
        value = section.pop(leaf)
        if old in MOVED_KEYS:
            *path, leaf = MOVED_KEYS[old].split(".")
            section = out
            for part in path:
                section = section.setdefault(part, {})
            section.setdefault(leaf, value)
    return out


def _merge(schema: Any, layers: Sequence[Any], where: Sequence[str]) -> Config:
    conf = OmegaConf.structured(schema)
    for layer, origin in zip(layers, where):
        try:
            conf = OmegaConf.merge(conf, layer)
        except OmegaConfBaseException as e:
            key = getattr(e, "full_key", None)
            msg = str(e).splitlines()[0]
            raise ConfigError(f"{origin}: bad config key {key!r}: {msg}") from None
    return OmegaConf.to_object(conf)


_YAML_BOOL_WORDS = {"on", "off", "yes", "no"}


def load_config(preset: Optional[str] = None, overrides: Sequence[str] = ()) -> Config:
    """Resolve ``preset`` (a name in ``configs/`` or a YAML path) plus ``key.sub=value`` overrides.

    Raises ConfigError naming the offending key on unknown keys or wrong types.
    """
    layers: list[Any] = []
    where: list[str] = []
    if preset:
        path = _preset_path(preset)
        for d in _read_yaml(path):
            layers.append(d)
            where.append(str(path))
    for ov in overrides:
        if "=" not in ov:
            raise ConfigError(f"override {ov!r} is not of the form key.sub=value")
        key = ov.split("=", 1)[0]
        if not key or key.startswith(".") or key.endswith("."):
            raise ConfigError(f"override {ov!r}: bad key {key!r}")
        value = ov.split("=", 1)[1]
        if value.strip().lower() in _YAML_BOOL_WORDS:
            # YAML 1.1 reads on/off/yes/no as booleans; keep the word (a str field such as
            # data.device_frames=off needs it, a bool field still parses it)
            ov = f'{key}="{value.strip()}"'
        try:
            layers.append(OmegaConf.from_dotlist([ov]))
        except OmegaConfBaseException as e:
            raise ConfigError(f"override {ov!r}: {str(e).splitlines()[0]}") from None
        where.append(f"override {ov!r}")
    cfg = _merge(Config, layers, where)
    validate_config(cfg)
    return cfg


# ----------------------------------------------------------------------------- value ranges
# Per section class, field -> rule: ">=N" / ">N" (numbers; every entry of a tuple), "[0,1]"
# (a probability), "[0,1)", or "a|b|c" (one of these strings). Checked after merging, before any
# command starts, so a bad value is named up front instead of failing after a compile.
_RANGES: dict[str, dict[str, str]] = {
    "DataConfig": {
        "n_points": ">=1", "horizon": ">=1", "frame_stride": ">=1", "n_queries": ">=1",
        "box_query_p": "[0,1]",
        "static_threshold": ">=0", "max_robot_episodes": ">=-1", "max_human_episodes": ">=-1",
        "robot_settings": ">=0", "human_settings": ">=0", "heldout_robot_episodes": ">=0",
        "heldout_settings": ">=0", "batch_size": ">=1", "num_workers": ">=0",
        "chunk_block_frames": ">=1", "compressor": "zstd|lz4|lz4hc|blosclz|zlib",
        "compression_level": ">=0", "dp3_fps": ">0", "read_threads": ">=1", "cache_mib": ">=0",
        "prefetch_batches": ">=1", "device_frames": "auto|on|off",
        "device_frames_max_mib": ">=0", "device_frames_read_frames": ">=1",
        "device_frames_read_threads": ">=1"},
    "SFCrConfig": {
        "n_groups": ">=1", "group_size": ">=1", "pointnet_dims": ">=1", "in_channels": ">=1",
        "d_model": ">=1", "n_heads": ">=1", "n_layers": ">=1", "mlp_ratio": ">=1",
        "horizon": ">=1", "n_tasks": ">=1", "group_drop_p": "[0,1]",
        "robot_group_fraction": "[0,1]", "attention_impl": "flax|xla|cudnn",
        "pos_freqs": ">=0", "pos_max_wavelength": ">0", "offset_scale": ">0", "loss": "l1|l2"},
    "QueryConfig": {"box_half_extent": ">0", "grid_voxel": ">0", "max_queries": ">=1"},
    "FCrPConfig": {
        "crop_half_extent": ">0", "n_crop_points": ">=1", "horizon": ">=1", "n_action": ">=1",
        "max_offset": ">=1", "action_dim": ">=1", "down_dims": ">=1", "kernel_size": ">=1",
        "n_groups": ">=1", "step_embed_dim": ">=1", "point_dims": ">=1", "point_out_dim": ">=1",
        "proprio_dim": ">=1", "flow_dim": ">=1", "mask_point_cloud_p": "[0,1]",
        "fixed_offset": ">=-1", "flow_every": ">=1", "skip_window": ">=0", "flow_chunk": ">=0",
        "normalizer_range_eps": ">0", "normalizer_samples": ">=-1",
        "crop_method": "random|fps|first", "action_anchor": "none|flow"},
    "DiffusionConfig": {
        "num_train_timesteps": ">=1", "beta_start": ">0", "beta_end": ">0",
        "prediction_type": "sample|epsilon", "clip_sample_range": ">0",
        "num_inference_steps": ">=1", "sampler": "ddim|ddpm", "eta": ">=0", "scan_unroll": ">=1",
        "solver": "sequential|picard", "picard_tol": ">=0", "picard_iters": ">=0"},
    "OptimConfig": {
        "lr": ">0", "weight_decay": ">=0", "b1": "[0,1)", "b2": "[0,1)", "warmup_steps": ">=0",
        "grad_clip": ">0", "ema_power": ">0", "ema_max_decay": "[0,1]"},
    "TrainConfig": {
        "steps": ">=1", "log_every": ">=1", "eval_every": ">=1", "ckpt_every": ">=1",
        "keep_checkpoints": ">=1", "eval_samples": ">=0", "eval_tracks": ">=1",
        "plot_samples": ">=0"},
    "CameraConfig": {"width": ">=1", "height": ">=1", "fovy": ">0", "depth_noise": ">=0",
                     "max_depth": ">0", "voxel_size": ">0", "visibility_tol": ">=0",
                     "n_query_frames": ">=1", "render_chunk": ">=0"},
    "ExpertConfig": {"speed": ">0", "speed_jitter": "[0,1)", "approach_noise": ">=0",
                     "hover_noise": ">=0", "pause_max": ">=0", "close_time": ">=0",
                     "min_segment": ">=0", "profile": "cosine|minjerk"},
    "SimConfig": {
        "settings": ">=0", "embodiment": "robot|human", "episodes": ">=1", "max_attempts": ">=1",
        "episode_steps": ">=0", "end_margin": ">=0", "length_bucket": ">=1", "substeps": ">=1",
        "timestep": ">0", "solver_iterations": ">=1", "ls_iterations": ">=1", "friction": ">=0",
        "randomisation": ">=0", "max_speed": ">0", "home_noise": ">=0", "n_tracks": ">=1",
        "batch_size": ">=1"},
    "PipelineConfig": {"min_depth": ">=0", "max_depth": ">0", "voxel_size": ">0",
                       "n_points": ">=1", "track_grid_stride": ">=1", "query_frames": ">=0",
                       "lk_window": ">=1", "lk_levels": ">=1", "fb_threshold": ">0",
                       "max_gap": ">=0", "workers": ">=1"},
    "MainConfig": {"predict_batch_size": ">=1", "dp3_down_dims": ">=1"},
    "EvalConfig": {"trials": ">=1", "batch_size": ">=1", "episode_steps": ">=-1",
                   "settings": ">=0"},
}


def _range_problem(value: Any, rule: str) -> Optional[str]:
    """What is wrong with ``value`` under ``rule``, or None."""
    if "|" in rule:
        choices = rule.split("|")
        return None if value in choices else f"must be one of {', '.join(choices)}"
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue  # types are OmegaConf's to check
        if rule.startswith("["):
            lo, hi = (float(x) for x in rule[1:-1].split(","))
            if not (lo <= v <= hi) or (rule.endswith(")") and v >= hi):
                return f"must lie in {rule}"
        elif rule.startswith(">="):
            if not v >= float(rule[2:]):
                return f"must be >= {rule[2:]}"
        elif rule.startswith(">") and not v > float(rule[1:]):
            return f"must be > {rule[1:]}"
    return None


def validate_config(cfg: Any, prefix: str = "") -> None:
    """Raise ConfigError naming the first field of ``cfg`` (a section or the root Config) out
    of its range, e.g. ``flow_train.log_every=0: must be >= 1``."""
    rules = _RANGES.get(type(cfg).__name__, {})
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            validate_config(value, key + ".")
            continue
        rule = rules.get(f.name)
        problem = _range_problem(value, rule) if rule else None
        if problem:
            shown = list(value) if isinstance(value, tuple) else value
            raise ConfigError(f"{key}={shown}: {problem}")


def to_dict(cfg: Any) -> dict:
    """Plain nested dict (tuples as lists) of a config dataclass, for YAML/JSON output."""
    def conv(v):
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v
    return conv(dataclasses.asdict(cfg))


def to_yaml(cfg: Any) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def save_config(cfg: Any, run_dir: str | os.PathLike) -> Path:
    """Write the resolved config to ``run_dir/config.yaml`` atomically."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return write_text(run_dir / "config.yaml", to_yaml(cfg))


def replace(cfg: Any, **changes: Any) -> Any:
    """``dataclasses.replace`` for nested frozen configs: ``replace(cfg, **{"data.seed": 3})``."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for k, v in changes.items():
        head, _, rest = k.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = v
        else:
            flat[head] = v
    for head, sub in nested.items():
        flat[head] = replace(getattr(cfg, head), **sub)
    return dataclasses.replace(cfg, **flat)
