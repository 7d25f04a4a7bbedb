"""The training configuration: every default in one place, overridden by a TOML file
(``[policy]``, ``[scenes]``, ``[schedule]``, ``[exploration]``, ``[optim]``, ``[validation]``;
see configs/train/).

Training runs in three phases, in order: ``bc`` (expert demonstrations with DART noise, behaviour
cloning), ``dagger`` (learner rollouts relabelled by the expert), ``td3`` (GA-DDPG: TD3 with the
goal auxiliary losses on a mixed expert / on-policy batch), then optionally ``hindsight``
(paper section 3.4 and Algorithm 1: learner rollouts on objects without an expert, the grasp
each successful episode closed at as every earlier state's goal label; trunks frozen, heads
tuned on expert and hindsight data).

The defaults are the shipped recipe, configs/train/gaddpg.toml; each ablation recipe
(configs/train/ablations/) changes what its row leaves out.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from core.suite import HOUSEHOLD_OBJECTS, SETTINGS
from policy.features import FeatureConfig
from policy.gaddpg import GADDPGConfig
from sim_handover.motion_families import generated_motion_names, motion_split
from sim_handover.objects import pool_split
from sim_handover.procedural import PREFIX as PROCEDURAL_PREFIX
from sim_handover.procedural import seed_split
from sim_handover.trial.runner import TrialConfig

PHASES = ("bc", "dagger", "td3", "hindsight")


def _in_motion_split(name: str, split: str) -> bool:
    try:
        return motion_split(name) == split
    except (KeyError, ValueError):
        return False


def _is_validation_object(name: str) -> bool:
    try:
        return name.startswith(PROCEDURAL_PREFIX) and seed_split(name) == "validation"
    except (KeyError, ValueError):
        return False


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """The training rollouts' scenes: which objects, which of the person's motions, which repeats,
    which camera."""

    # library object names, pool_NNN names, proc-<family>-<seed> names of the training seeds, or
    # the groups "library" (the ten household objects `handover trials --objects all` judges),
    # "pool_train" (the procedural pool's training half) and "procedural" (procedural_objects
    # generated objects of the training seeds, sim_handover/procedural.py)
    objects: tuple[str, ...] = ("library", "pool_train")
    procedural_objects: int = 0  # with "procedural" in objects: this many, the families in turn
    # the person's motions: the paper's settings, gen-<family>-<seed> names of the training seeds,
    # or "generated" (generated_motions motions of the training seeds, sim_handover/motion_families.py)
    settings: tuple[str, ...] = SETTINGS
    generated_motions: int = 0  # with "generated" in settings: this many, the families in turn
    # share of the rollouts on a generated motion when settings holds both kinds; each kind drawn
    # uniformly within itself
    generated_motion_fraction: float = 0.5
    # share of the rollouts under the `faults` suite's camera (a fifth of the frames lost, the
    # rest 100 ms late), so the policy learns to act on what a faulty camera gives
    faulty_camera_fraction: float = 0.0
    # share of the rollouts drawn from the library when it and other objects are in: the
    # evaluation judges the library objects, the others add variety of shape
    library_fraction: float = 0.75
    pool_objects: int = 200  # this many pool_train objects (a seeded pick); 0: all of them
    # training rollout j of iteration i is trial repeat first_repeat + i * 1000 + j of batch seed
    # `seed`: 1000000 lies above any evaluation's --repeats, so no training rollout is a scene of
    # `handover trials --seed S` (with 0 the first iterations draw some of them)
    first_repeat: int = 1_000_000
    # [name, weight] pairs: an object's share of the draws within its group (library or the
    # others) is its weight over the group's sum, unnamed objects weighing 1, so the objects the
    # learner fails most get more rollouts; empty: uniform draws
    object_weights: tuple[tuple[str, float], ...] = (("mug", 2.0), ("spoon", 2.0), ("pen", 1.5), ("medicine_box", 1.5))
    # the hindsight phase's objects, which no expert sees: library names, pool_NNN (test ones
    # too: fine-tuning on the objects the robot meets) or object spec files (*.toml)
    hindsight_objects: tuple[str, ...] = ()

    def __post_init__(self):
        unknown = [s for s in self.settings if s not in SETTINGS and s != "generated" and not _in_motion_split(s, "train")]
        if unknown or not self.settings:
            raise ValueError(f"scenes.settings: {unknown or 'empty'}: choose from {', '.join(SETTINGS)}, "
                             "'generated' or gen-<family>-<seed> names of the training seeds")
        if not self.objects:
            raise ValueError("scenes.objects: empty")
        for name, count, group in (("procedural_objects", self.procedural_objects, "procedural" in self.objects),
                                   ("generated_motions", self.generated_motions, "generated" in self.settings)):
            if count < 0 or bool(count) != group:
                raise ValueError(f"scenes.{name} must be > 0 exactly when its group is named "
                                 f"(objects 'procedural', settings 'generated'), got {count}")
        if self.first_repeat < 0:
            raise ValueError(f"scenes.first_repeat must be >= 0, got {self.first_repeat}")
        for name in ("library_fraction", "generated_motion_fraction", "faulty_camera_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"scenes.{name} must be in [0, 1], got {getattr(self, name)}")
        names = [name for name, _ in self.object_weights]
        if len(set(names)) < len(names) or any(not w > 0 for _, w in self.object_weights):
            raise ValueError("scenes.object_weights: each object once, with a weight > 0; "
                             f"got {list(self.object_weights)}")

    def motions(self) -> tuple[list[str], list[str]]:
        """(paper settings, generated motions) of the scenes."""
        paper = [s for s in self.settings if s in SETTINGS]
        generated = [s for s in self.settings if s not in SETTINGS and s != "generated"]
        if "generated" in self.settings:
            generated += generated_motion_names(self.generated_motions, "train")
        return paper, list(dict.fromkeys(generated))


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """How many iterations each phase runs, and what one iteration does."""

    bc_iterations: int = 16  # behaviour cloning on expert demonstrations
    dagger_iterations: int = 40  # learner rollouts, every state labelled with the expert's action
    # TD3 with the goal auxiliary losses; 0: the learner is BC + DAgger, whose best validated
    # snapshot TD3 has not bettered (the ablation's TD3 row, configs/train/ablations/td3.toml)
    td3_iterations: int = 0
    hindsight_iterations: int = 0  # after td3; needs scenes.hindsight_objects
    demos_per_iteration: int = 48  # expert trials per bc iteration
    rollouts_per_iteration: int = 32  # learner trials per dagger / td3 iteration
    updates_per_iteration: int = 100  # actor updates per bc and dagger iteration
    td3_updates_per_iteration: int = 50  # per td3 iteration (critic + delayed actor updates, several times dearer)
    # td3: the actor ignores Q for this many first td3 iterations, while the critic learns the
    # returns of the DAgger policy
    critic_warmup_iterations: int = 9
    checkpoint_every: int = 4  # iterations between resumable checkpoints (state.pt and the buffers)

    def __post_init__(self):
        counts = dataclasses.asdict(self)
        bad = {k: v for k, v in counts.items() if v < 0 or (k == "checkpoint_every" and v < 1)}
        if bad:
            raise ValueError(f"schedule: counts must be >= 0 (checkpoint_every >= 1), got {bad}")
        if self.bc_iterations < 1:
            raise ValueError("schedule.bc_iterations must be >= 1: every later phase learns from the demonstrations")

    @property
    def iterations(self) -> int:
        return self.bc_iterations + self.dagger_iterations + self.td3_iterations + self.hindsight_iterations

    def phase(self, iteration: int) -> str:
        ends = np.cumsum([self.bc_iterations, self.dagger_iterations, self.td3_iterations])
        return PHASES[int(np.searchsorted(ends, iteration, side="right"))]

    def td3_index(self, iteration: int) -> int:
        return iteration - self.bc_iterations - self.dagger_iterations


@dataclasses.dataclass(frozen=True)
class ExplorationConfig:
    """Noise in the demonstrations (DART) and in the learner's rollouts."""

    dart_probability: float = 0.3  # of the expert's steps perturbed in a demonstration
    dart_translation_m: float = 0.04  # uniform in +-this per axis (REFERENCE.md)
    dart_rotation_rad: float = 0.2  # ... and in +-this about each axis
    expert_init_max_steps: int = 15  # learner rollouts start with 0..this many expert steps
    dagger_labels: bool = True  # learner states get the expert's action as a BC label (DAgger)
    # td3 learner rollouts that hand over take the grasp their final attempt closed at as its
    # states' goal labels instead of the expert's (hindsight relabelling, paper section 3.4)
    hindsight_goals: bool = False
    # td3 exploration: uniform noise on the actor's action, decaying linearly over the td3 phase
    # from the start to the end values
    noise_start_m: float = 0.03
    noise_start_rad: float = math.radians(8.0)
    noise_end_m: float = 0.005
    noise_end_rad: float = math.radians(1.0)

    def noise(self, fraction: float) -> tuple[float, float]:
        f = min(max(fraction, 0.0), 1.0)
        return (self.noise_start_m + f * (self.noise_end_m - self.noise_start_m),
                self.noise_start_rad + f * (self.noise_end_rad - self.noise_start_rad))


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """The updates: batches, learning rates, losses, targets and buffers."""

    batch_size: int = 128
    onpolicy_fraction: float = 0.7  # of a batch, once the on-policy buffer has data
    lr: float = 3e-4  # heads and MLPs
    lr_trunk: float = 1e-3  # point trunks
    lr_decay: float = 0.5  # step decay ...
    lr_decay_every: int = 2000  # ... every this many of the network's own updates (the critic's from td3 on)
    goal_aux: bool = True  # goal auxiliary losses on actor (and critic in td3)
    # the goal heads' label: "expert", the grasp the expert aims at (chosen with hysteresis, so a
    # function of the trajectory's history); "set", the nearest of the expert's goal and the
    # candidate grasps nearest the hand (policy.training.replay.GOAL_CANDIDATES): any of them is right
    goal_loss: str = "expert"
    # lambda of the td3 actor loss (the paper's 0.2): mostly behaviour cloning, so that a short
    # TD3 phase refines the DAgger policy instead of undoing it
    bc_weight: float = 0.95
    gamma: float = 0.95
    # Polyak rate of the actor target and of the critic target's trunk, Q1 and goal heads (the
    # paper's 0.001): a TD3 phase of a few hundred updates would barely move the paper's targets
    tau: float = 0.005
    twin2_copy_every: int = 200  # the critic target's Q2 head: hard copy every this many td3 updates (the paper's 3000)
    policy_delay: int = 2  # td3: one actor update per this many critic updates
    # decay of an exponential average of the actor's weights, taken after every actor step;
    # rollouts, the held-out loss and the saved policies use the average. 0: the actor itself.
    # Needs statistics_batches: the average has no BatchNorm statistics of its own
    actor_average: float = 0.0
    # the acting actor's BatchNorm statistics recomputed on this many batches after every
    # iteration's updates (Agent.refresh_statistics); 0 keeps the running averages training
    # leaves (momentum 0.1: about its last ten batches), which fit the weights that act far worse
    statistics_batches: int = 16
    target_noise: float = 0.2  # TD3 target smoothing, in fractions of the action bound ...
    target_noise_clip: float = 0.5  # ... clipped to this
    smooth_l1: bool = True  # critic TD loss as in the original code
    bf16: bool = False  # autocast the network passes to bfloat16 (CPU AMX / GPU)
    expert_capacity: int = 50_000  # transitions kept of the expert's (demonstrations, DAgger labels)
    onpolicy_capacity: int = 100_000  # ... and of the learner's rollouts


@dataclasses.dataclass(frozen=True)
class ValidationConfig:
    """Model selection (policy/training/validation.py): the actor runs `handover trials`' trials
    on these scenes every ``every`` iterations after bc; ``policy.pt`` is the best snapshot,
    because the learner's success swings from one iteration to the next."""

    every: int = 8  # 0: no validation, policy.pt is the last actor
    objects: tuple[str, ...] = tuple(HOUSEHOLD_OBJECTS)  # the evaluation's objects ...
    settings: tuple[str, ...] = SETTINGS
    repeats: int = 1
    seed: int = 1  # ... under another batch seed than the test trials' 0

    def __post_init__(self):
        if self.every < 0 or self.repeats < 1:
            raise ValueError(f"validation: every must be >= 0 and repeats >= 1, got {self.every}, {self.repeats}")
        if self.seed == 0:
            raise ValueError("validation.seed: 0 is the batch seed of the test trials (`handover trials` "
                             "default); select on other scenes, e.g. 1")
        known = set(HOUSEHOLD_OBJECTS) | set(pool_split("train"))
        unknown = [o for o in self.objects if o not in known and not _is_validation_object(o)]
        if unknown or not self.objects:
            raise ValueError(f"validation.objects: {unknown or 'empty'} not library, pool_train or proc-<family>-<seed> "
                             "objects of the validation seeds (held-out test objects stay unseen)")
        bad = [s for s in self.settings if s not in SETTINGS and not _in_motion_split(s, "validation")]
        if bad or not self.settings:
            raise ValueError(f"validation.settings: unknown {bad or 'empty'}; choose from {', '.join(SETTINGS)} "
                             "or gen-<family>-<seed> motions of the validation seeds")


# The shipped policy (policy/gaddpg.py GADDPGConfig and policy/features.py FeatureConfig say what
# each field does): 128 of the person's hand points beside the 1024 object points, the points led
# by the track's velocity over one policy step (0.15 s) and the object points aggregated over the
# track's last 8 frames, and up to 2 final-approach steps toward the goal head's grasp before a
# close. GADDPGConfig's own defaults stay the plain policy: a checkpoint that lacks a field loads
# at that default.
SHIPPED_POLICY = GADDPGConfig(features=FeatureConfig(hand_points=128, lead_s=0.15, aggregate_frames=8),
                              final_approach_steps=2)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """``handover train``'s configuration; its defaults are the shipped recipe
    (configs/train/gaddpg.toml spells them out)."""

    seed: int = 0  # the initial weights, the scene draws and every rollout's noise
    workers: int = 2  # rollout processes; 1 runs them in this process
    device: str = "auto"  # of the updates: auto (cuda if present), cpu or cuda
    threads: int = 0  # torch threads for the updates; 0: torch's default
    safety_layer: bool = True  # rollouts and demonstrations through the safety stage, as `handover trials`
    policy: GADDPGConfig = SHIPPED_POLICY
    trial: TrialConfig = TrialConfig()  # the rollouts' world, camera, judge and expert: `handover trials`' defaults
    scenes: SceneConfig = SceneConfig()
    schedule: ScheduleConfig = ScheduleConfig()
    exploration: ExplorationConfig = ExplorationConfig()
    optim: OptimConfig = OptimConfig()
    validation: ValidationConfig = ValidationConfig()

    def __post_init__(self):
        if self.seed < 0 or self.workers < 1 or self.threads < 0:
            raise ValueError(f"seed and threads must be >= 0 and workers >= 1, "
                             f"got {self.seed}, {self.threads}, {self.workers}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.optim.actor_average and not self.optim.statistics_batches:
            raise ValueError("optim.actor_average needs optim.statistics_batches >= 1: the average has no "
                             "BatchNorm statistics of its own otherwise")
        if self.optim.goal_loss not in ("expert", "set"):
            raise ValueError(f"optim.goal_loss must be expert or set, got {self.optim.goal_loss!r}")
        if self.optim.statistics_batches < 0:
            raise ValueError(f"optim.statistics_batches must be >= 0, got {self.optim.statistics_batches}")
        if self.schedule.hindsight_iterations and not self.scenes.hindsight_objects:
            raise ValueError("schedule.hindsight_iterations > 0 needs scenes.hindsight_objects")
