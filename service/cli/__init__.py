"""The ``zenloc`` command line: one Typer app, its commands in modules by role.

    zenloc serve   [--listen EP] [--connect EP] [--mode peer|client|router] [--config FILE.json]
                   [--data-dir DIR | --map FILE] [--users FILE] ...        service/cli/serve.py
    zenloc router  [--listen tls/0.0.0.0:7447] [--users FILE] [--tls-cert F --tls-key F]
    zenloc certs   DIR --host NAME [--host ADDR ...]
    zenloc replay  LOG [--robot NAME] [--connect EP] [--realtime] [--relations FILE] ...
    zenloc run     LOG [--relations FILE] [--trajectory-out FILE] [--seconds N] [--json FILE]  service/cli/runs.py
    zenloc convert LOG OUT                        a CARMEN log as a ROS 2 bag (OUT.bag: ROS 1)
    zenloc eval    TRAJ.tum --relations FILE
    zenloc status  [--connect EP] [--robot NAME]                             service/cli/maps.py
    zenloc map save ROBOT FILE | map info FILE | map export FILE [--png --g2o --tum --kitti]
    zenloc relocalize ROBOT [--x X --y Y --theta T]
    zenloc register SOURCE TARGET [--zlock] [--max-distance M] [--json FILE]  service/cli/tools.py
    zenloc graph optimize IN.g2o OUT.g2o [--robust]
    zenloc plot TRAJ [--reference REF.tum] [--map MAP.png|FILE.zlmap] [--out plot.png]
    zenloc view    [--connect EP] [--port 8080] [--foxglove-port 8765]       service/cli/view.py
    zenloc record  OUT.mcap [--connect EP] [--seconds N]

Every command that connects takes --user/--password-file/--tls-ca (or ZENLOC_USER,
ZENLOC_PASSWORD_FILE, ZENLOC_TLS_CA). Exit codes: service/cli/common.py (exit_code).
docs/cli.md has every command and option.
"""

# each module adds its commands to app, in this order (zenloc --help lists them so)
from service.cli import serve  # noqa: F401,I001
from service.cli import runs  # noqa: F401
from service.cli import maps  # noqa: F401
from service.cli import tools  # noqa: F401
from service.cli import view  # noqa: F401
from service.cli.common import app, exit_code
from evaluation.relations import CARTOGRAPHER_PUBLISHED, relations_within

__all__ = ["app", "exit_code", "main", "CARTOGRAPHER_PUBLISHED", "relations_within"]


def main() -> None:  # pragma: no cover - console entry point alternative
    app(prog_name="zenloc")
