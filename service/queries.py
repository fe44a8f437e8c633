"""The service's queryables: every robot's pose, tf, trajectory, status, map, relocalization,
exploration and plans, and the service's own status.

    snapshot queries (pose, tf, status): answered on zenoh's thread from the robot's snapshot,
        never waiting for its worker, so they stay fast whatever the pipelines do
    worker queries (trajectory, map, loops, relocalize, explore, plan): handed to the robot's worker
        (it owns the pipeline), answered between two of its messages

A concrete key answers one robot (or says why not); a wildcard (``zenloc/*/pose``) answers
every robot that has something, skipping the others.
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, Callable

import zenoh

from proto import keys, wire
from proto.errors import NotReady, ProtoError, ValidationFailed, ZenlocError
from proto.models import (ErrorReply, RelocalizeResult2D, parse_map_query, parse_plan_query, parse_pose_query,
                          parse_relocalize_query)
from service.robot import Robot, estimate

if TYPE_CHECKING:
    from service.server import ZenlocService

__all__ = ["QueryHandlers"]

log = logging.getLogger("zenloc.service")


def check_no_parameters(query: zenoh.Query) -> None:
    text = str(query.parameters)
    for item in text.replace("&", ";").split(";"):
        name = item.partition("=")[0]
        if name and not name.startswith("_"):  # "_..." is zenoh-reserved
            raise ValidationFailed(f"unknown selector parameter {name[:64]!r} (this query takes none)",
                                   [(name[:64], "unknown parameter")])


_check_no_parameters = check_no_parameters


def _has_wildcard(key: str) -> bool:
    return "*" in key


class QueryHandlers:
    """The queryables of one ZenlocService (declared by ``declare``, undeclared by the service)."""

    def __init__(self, service: "ZenlocService"):
        self.service = service

    def declare(self, session: zenoh.Session) -> list:
        """Every queryable, zenloc/<robot>/status and zenloc/status last: a robot that sees its
        status answer knows everything else is declared (declarations travel in order)."""
        return [session.declare_queryable(key, handler) for key, handler in (
            (keys.POSE_QUERY_ALL, self._on_pose_query),
            (keys.TF_QUERY_ALL, self._on_tf_query),
            (keys.TRAJECTORY_QUERY_ALL, self._on_trajectory_query),
            (keys.MAP_QUERY_ALL, self._on_map_query),
            (keys.RELOCALIZE_QUERY_ALL, self._on_relocalize_query),
            (keys.EXPLORE_QUERY_ALL, self._on_explore_query),
            (keys.PLAN_QUERY_ALL, self._on_plan_query),
            (keys.LOOPS_QUERY_ALL, self._on_loops_query),
            # the last two: what a robot (its own status) or an operator waits for
            (keys.ROBOT_STATUS_ALL, self._on_robot_status_query),
            (keys.status(), self._on_status_query),
        )]

    def _targets(self, query: zenoh.Query, key_of: Callable[[str], str]) -> tuple[list[tuple[Robot, str]], bool]:
        """Robots a query addresses, with the key to reply on; (targets, concrete)."""
        qkey = str(query.key_expr)
        if not _has_wildcard(qkey):
            name = keys.parse(qkey).robot
            if not self.service.owns(name):
                return [], True  # a fleet: the robot's owner answers, the other hosts stay silent
            return [(self.service.robot(name), qkey)], True
        ke = zenoh.KeyExpr(qkey)
        robots = self.service.robot_list()
        return [(r, key_of(r.name)) for r in robots if ke.intersects(key_of(r.name))], False

    @staticmethod
    def _reply_error(query: zenoh.Query, exc: BaseException) -> None:
        try:
            query.reply_err(wire.encode(ErrorReply.from_exception(exc, key=str(query.key_expr))))
        except Exception:
            log.debug("could not send error reply", exc_info=True)

    def _query_failed(self, query: zenoh.Query, exc: BaseException) -> None:
        if not isinstance(exc, (ProtoError, ZenlocError)):
            log.exception("unexpected error answering %s", query.selector, exc_info=exc)
        else:
            # a client asking too early or for a robot we do not know: routine, not a warning
            self.service.limiter.warning(("query", getattr(exc, "code", "internal")),
                                  f"query {str(query.selector)[:200]!r}: [{exc.code}] {exc}", logging.INFO)
        self._reply_error(query, exc)

    def _answer_snapshots(self, query: zenoh.Query, key_of: Callable[[str], str], parse: Callable[[zenoh.Query], object],
                          reply_of: Callable[[Robot, object], bytes]) -> None:
        """Answer from each addressed robot's snapshot on zenoh's thread (never waits on a
        worker): ``reply_of(robot, parse(query))``; a wildcard query skips robots with nothing
        yet, a concrete one is told why."""
        try:
            arg = parse(query)
            targets, concrete = self._targets(query, key_of)
            for robot, key in targets:
                try:
                    query.reply(key, reply_of(robot, arg))
                except NotReady:
                    if concrete:
                        raise
        except Exception as exc:
            self._query_failed(query, exc)
        finally:
            query.drop()

    def _on_pose_query(self, query: zenoh.Query) -> None:
        self._answer_snapshots(query, keys.pose, lambda q: parse_pose_query(str(q.parameters)).stamp,
                               Robot.pose_reply)

    def _on_tf_query(self, query: zenoh.Query) -> None:
        self._answer_snapshots(query, keys.tf, _check_no_parameters, lambda robot, _: robot.tf_reply())

    def _on_trajectory_query(self, query: zenoh.Query) -> None:
        targets = self._worker_targets(query, keys.trajectory)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: wire.encode(robot.trajectory()))

    def _on_loops_query(self, query: zenoh.Query) -> None:
        """zenloc/<robot>/loops: the accepted loop closures as segments (LoopClosures2D)."""
        targets = self._worker_targets(query, keys.loops)
        if targets is not None:
            self._answer_on_workers(query, targets, Robot.loops_reply)

    def _on_map_query(self, query: zenoh.Query) -> None:
        """zenloc/<robot>/map[?format=file|grid|png]: a 2D robot's map file (SQLite bytes), a
        turntable robot's traversability grid (TraversabilityMap, or PNG bytes)."""
        targets, req = self._parsed_targets(query, keys.map, parse_map_query)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: robot.backend.map_reply(req.format))

    def _on_explore_query(self, query: zenoh.Query) -> None:
        """zenloc/<robot>/explore: the next scan position (ExploreTarget, with the path to it)."""
        targets = self._worker_targets(query, keys.explore)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: robot.backend.explore())

    def _on_plan_query(self, query: zenoh.Query) -> None:
        """zenloc/<robot>/plan?x=&y=: an A* path on the traversability grid (Path2D)."""
        targets, req = self._parsed_targets(query, keys.plan, parse_plan_query)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: robot.backend.plan(req.x, req.y))

    def _parsed_targets(self, query: zenoh.Query, key_of: Callable[[str], str], parse):
        """(robots addressed, parsed parameters); (None, None) when answered with an error."""
        try:
            req = parse(str(query.parameters))
            return self._targets(query, key_of)[0], req
        except Exception as exc:
            self._query_failed(query, exc)
            query.drop()
            return None, None

    def _worker_targets(self, query: zenoh.Query, key_of: Callable[[str], str]):
        """The robots a parameterless worker query addresses; None when it was answered with an error."""
        try:
            _check_no_parameters(query)
            return self._targets(query, key_of)[0]
        except Exception as exc:
            self._query_failed(query, exc)
            query.drop()
            return None

    def _on_relocalize_query(self, query: zenoh.Query) -> None:
        try:
            req = parse_relocalize_query(str(query.parameters))
            targets, _ = self._targets(query, keys.relocalize)
        except Exception as exc:
            self._query_failed(query, exc)
            query.drop()
            return

        def answer(robot: Robot) -> bytes:
            r = robot.backend.relocalize(req.hint, req.sigma_xy, req.sigma_theta)
            pose = estimate(r["stamp"], r["pose"], r["covariance"], "relocalize") if r["success"] else None
            log.info("robot %s: relocalization %s in %.2f s (%s)", robot.name,
                     "succeeded" if r["success"] else "failed", r["seconds"], r["reason"])
            return wire.encode(RelocalizeResult2D(success=r["success"], pose=pose, score=max(0.0, r["score"]),
                                                  confidence=min(1.0, max(0.0, r["confidence"])),
                                                  reason=r["reason"][:2000], seconds=r["seconds"],
                                                  candidates=r["candidates"]))

        self._answer_on_workers(query, targets, answer)

    def _answer_on_workers(self, query: zenoh.Query, targets, make: Callable[[Robot], bytes]) -> None:
        """Reply to ``query`` from each target robot's worker (it owns the pipeline), between two
        of its messages; the query is finalized (dropped) once every addressed robot replied."""
        if not targets:
            query.drop()
            return
        remaining = [len(targets)]
        lock = threading.Lock()

        def done() -> None:
            with lock:
                remaining[0] -= 1
                last = remaining[0] == 0
            if last:
                query.drop()

        def answer(robot: Robot, key: str) -> None:
            try:
                query.reply(key, make(robot))
            except Exception as exc:
                self._query_failed(query, exc)
            finally:
                done()

        for robot, key in targets:
            try:
                robot.request(lambda r=robot, k=key: answer(r, k))
            except ZenlocError as exc:
                self._reply_error(query, exc)
                done()

    def _on_robot_status_query(self, query: zenoh.Query) -> None:
        try:
            _check_no_parameters(query)
            targets, _ = self._targets(query, keys.robot_status)
            for robot, key in targets:
                query.reply(key, wire.encode(robot.status()))
        except Exception as exc:
            self._query_failed(query, exc)
        finally:
            query.drop()

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            _check_no_parameters(query)
            query.reply(keys.status(), wire.encode(self.service.status()))
        except Exception as exc:
            self._query_failed(query, exc)
        finally:
            query.drop()
