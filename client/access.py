"""Who may say what on the LAN: zenoh user/password accounts and access-control rules.

A deployment has one account for the service (every service host of a fleet logs in with
it), operator accounts, and one per robot, in zenoh's own ``user:password`` dictionary
file. The router (or a service that robots reach directly) logs every session in against
that file and enforces rules generated from it, so that robot ``r`` can only

* publish its inputs:          ``zenloc/r/odom``, ``zenloc/r/scan/<sensor>``
* subscribe to and query its own keys: ``zenloc/r/**`` (not ``zenloc/status``, which names
  every robot of the fleet)

an operator (``operators``: ``zenloc status``, ``zenloc view``) may subscribe to and query
everything under ``zenloc/**`` (the fleet's status, every robot's outputs) but publish
nothing, and the service account may do anything under ``zenloc/**``. Anything else is denied,
and zenoh drops a denied message at the router, before it reaches the service: a robot
cannot write into another robot's keys, spoof the service's outputs, or read another
robot's poses. The robot names are the account names, so they obey proto.names (no
wildcard, separator or selector character can become part of a key).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from proto import keys
from proto.errors import InvalidName
from proto.names import validate_name

from proto.errors import BadInput, DataError

__all__ = ["AccessControl", "DEFAULT_OPERATORS", "read_users", "acl_rules", "rate_limits"]

# every message type zenoh's access control knows
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_MAX_USERS = 4096
#: accounts that are operators when a users file has them (``--operator`` names others)
DEFAULT_OPERATORS = ("operator",)


class AccessControl(BaseModel):
    """The rules a router or listening service enforces: one service account, robot accounts."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    service_user: str = Field("zenloc", description="the account the zenloc service logs in with")
    robots: list[str] = Field(default_factory=list, description="robot accounts; each may only publish "
                                                                "under zenloc/<its name>/")
    operators: list[str] = Field(default_factory=list, description="operator accounts: may read the fleet's "
                                                                   "status and every robot's outputs, publish "
                                                                   "nothing")

    @field_validator("service_user")
    @classmethod
    def _service_name(cls, v: str) -> str:
        return _name(v, "service user")

    @field_validator("robots", "operators")
    @classmethod
    def _robot_names(cls, v: list[str]) -> list[str]:
        for name in v:
            _name(name, "account")
        if len(set(v)) != len(v):
            raise ValueError("account names repeat")
        return v

    @model_validator(mode="after")
    def _roles_apart(self) -> "AccessControl":
        both = sorted(set(self.robots) & set(self.operators) | ({self.service_user} & set(self.operators)))
        if both:
            raise ValueError(f"accounts with two roles (an account has one role): {both}")
        return self

    @classmethod
    def from_users(cls, users_file: Path, service_user: str = "zenloc",
                   operators: tuple[str, ...] | list[str] | None = None) -> "AccessControl":
        """Every account in ``users_file`` but the service's and the operators' is a robot of the
        same name. ``operators`` named must be in the file (and not the service's account);
        ``None``: those of DEFAULT_OPERATORS the file has."""
        users = read_users(users_file)
        if service_user not in users:
            raise BadInput(f"the service account {service_user!r} is not in {users_file}")
        if operators is None:
            ops = sorted(u for u in users if u in DEFAULT_OPERATORS and u != service_user)
        else:
            missing = sorted(set(operators) - set(users))
            if missing:
                raise BadInput(f"operator account(s) {missing} not in {users_file}")
            if service_user in operators:
                raise BadInput(f"the service account {service_user!r} cannot also be an operator")
            ops = sorted(set(operators))
        return cls(service_user=service_user, operators=ops,
                   robots=sorted(u for u in users if u != service_user and u not in ops))


def _name(v: str, what: str) -> str:
    try:
        return validate_name(v, what)
    except InvalidName as exc:
        raise ValueError(str(exc)) from None


def read_users(path: Path) -> dict[str, str]:
    """zenoh's usrpwd dictionary: one ``user:password`` per line, validated.

    Names must be key-safe (they become robots' key prefixes), passwords non-empty."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"cannot read users file {path}: {exc}") from None
    users: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not password:
            raise BadInput(f"{path}:{n}: expected 'user:password'")
        try:
            validate_name(user, "user")
        except InvalidName as exc:
            raise BadInput(f"{path}:{n}: {exc}") from None
        if user in users:
            raise BadInput(f"{path}:{n}: user {user!r} appears twice")
        users[user] = password
    if not users:
        raise BadInput(f"users file {path} has no accounts")
    if len(users) > _MAX_USERS:
        raise BadInput(f"users file {path} has {len(users)} accounts (max {_MAX_USERS})")
    return users


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def acl_rules(access: AccessControl) -> dict:
    """zenoh's ``access_control`` section for ``access`` (deny by default)."""
    p = keys.PREFIX
    rules = [
        _rule("service", _ALL_MESSAGES, ["ingress", "egress"], [f"{p}/**"]),
        # robots learn which subscribers and queryables exist (so a publisher sees that the
        # service is listening); declarations carry no data
        _rule("robot-sees-declarations", ["declare_subscriber", "declare_queryable"], ["egress"], [f"{p}/**"]),
    ]
    subjects = [{"id": "service", "usernames": [access.service_user]}]
    policies = [{"rules": ["service"], "subjects": ["service"]}]
    if access.operators:
        rules += [
            _rule("operator-asks", ["declare_subscriber", "query", "declare_liveliness_subscriber",
                                    "liveliness_query"], ["ingress"], [f"{p}/**"]),
            _rule("operator-answers", ["put", "delete", "reply", "liveliness_token"], ["egress"], [f"{p}/**"]),
        ]
        subjects.append({"id": "operators", "usernames": list(access.operators)})
        policies.append({"rules": ["operator-asks", "operator-answers", "robot-sees-declarations"],
                         "subjects": ["operators"]})
    for r in access.robots:
        rules += [
            _rule(f"{r}-inputs", ["put"], ["ingress"], [keys.odom(r), f"{p}/{r}/scan/*"]),
            _rule(f"{r}-asks", ["declare_subscriber", "query"], ["ingress"], [f"{p}/{r}/**"]),
            _rule(f"{r}-answers", ["put", "reply"], ["egress"], [f"{p}/{r}/**"]),
        ]
        subjects.append({"id": f"robot-{r}", "usernames": [r]})
        policies.append({"rules": [f"{r}-inputs", f"{r}-asks", f"{r}-answers", "robot-sees-declarations"],
                         "subjects": [f"robot-{r}"]})
    if access.operators:
        rules += [
            _rule("operator.asks", ["declare_subscriber", "query"], ["ingress"], [f"{p}/**"]),
            _rule("operator.answers", ["put", "reply"], ["egress"], [f"{p}/**"]),
        ]
        subjects.append({"id": "operator.accounts", "usernames": list(access.operators)})
        policies.append({"rules": ["operator.asks", "operator.answers", "robot-sees-declarations"],
                         "subjects": ["operator.accounts"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def rate_limits(max_rate: float) -> list[dict]:
    """zenoh's ``downsampling`` section: on each connected session, a message on a robot's odom
    (or scan) key that comes sooner than ``1 / max_rate`` s after the previous one passed is
    dropped - an interval, not a budget, so a burst is thinned too. zenoh drops it before the
    service sees it, silently: set the rate above what any sensor sends, bursts included (the
    service answers everything that does reach it). One flooding session then costs the
    service at most ``max_rate`` messages per second per key pattern."""
    p = keys.PREFIX
    return [{"id": "robot-inputs", "flows": ["ingress"], "messages": ["put"],
             "rules": [{"key_expr": f"{p}/*/odom", "freq": float(max_rate)},
                       {"key_expr": f"{p}/*/scan/*", "freq": float(max_rate)}]}]
