"""The car world of the paper: N kinematic-bicycle robots, N goals, M circular obstacles.

`CarWorld` (`mamps.cars.world`) is the one front door: a frozen configuration whose methods
are pure JAX functions over a frozen `CarState`. Inside, one module per concept:

- `state`: `CarState`;
- `dynamics`: the Euler step; `trig`: its float32 polynomial sin, cos and tan;
- `clearances` and `safety`: clearances, contacts, swept safety, the early decision;
- `backups`: `Brake`, `Swerve`, `Committed`, `Planned` behind the `Backup` protocol;
- `broad_phase`: exact pair lists for backups whose rollouts are per car;
- `robust`: the slip tube of a disturbed world;
- `task`: observations, rewards, reaching and truncation;
- `eager`: each world method as one compiled program when called outside a trace.
"""

from mamps.cars.backups import (
    BACKUP_POLICIES,
    BACKUPS,
    Backup,
    BackupChoice,
    BackupName,
    Brake,
    Committed,
    Planned,
    Swerve,
)
from mamps.cars.broad_phase import BROAD_PHASE_MIN_AGENTS
from mamps.cars.dynamics import COND_MIN_AGENTS
from mamps.cars.eager import EAGER_PROGRAMS
from mamps.cars.eager import eager_program as _eager_program  # noqa: F401  (for the tests)
from mamps.cars.robust import SLIP_ROUNDING
from mamps.cars.state import F32, CarState
from mamps.cars.trig import SINCOS_LIMIT
from mamps.cars.trig import sincos as _sincos  # noqa: F401  (for the tests)
from mamps.cars.trig import sincos_poly as _sincos_poly  # noqa: F401  (for the tests)
from mamps.cars.trig import tan_quarter_pi as _tan_quarter_pi  # noqa: F401  (for the tests)
from mamps.cars.world import PLACEMENT_DENSITY, PLACEMENT_TRIES, CarWorld

__all__ = [
    "BACKUPS",
    "BACKUP_POLICIES",
    "BROAD_PHASE_MIN_AGENTS",
    "COND_MIN_AGENTS",
    "EAGER_PROGRAMS",
    "F32",
    "PLACEMENT_DENSITY",
    "PLACEMENT_TRIES",
    "SINCOS_LIMIT",
    "SLIP_ROUNDING",
    "Backup",
    "BackupChoice",
    "BackupName",
    "Brake",
    "CarState",
    "CarWorld",
    "Committed",
    "Planned",
    "Swerve",
]
