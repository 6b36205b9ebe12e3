"""Labels: task labels on grasps (they follow the grasp's lineage) and affordance labels
on clusters (they reach the cluster's grasps); removing one removes what it propagated."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response, status
from sqlalchemy.orm import Session

from segxferd.api.convert import label_out
from segxferd.api.deps import ReadSessionFactoryDep, SessionFactoryDep, SettingsDep
from segxferd.api.ids import ClusterId, GraspId, LabelId, PageSize
from segxferd.api.schemas import LabelCreate, LabelCreated, LabelName, LabelOut, Page
from segxferd.store import labels as store
from segxferd.store.models import Label, LabelKind, LabelTarget
from segxferd.store.queries import decode_id_cursor

router = APIRouter(tags=["labels"])


def _created(session: Session, label: Label) -> LabelCreated:
    return LabelCreated(
        **label_out(label).model_dump(), propagated=store.propagated_count(session, label.id)
    )


@router.post(
    "/v1/grasps/{grasp_id}/labels",
    response_model=LabelCreated,
    status_code=status.HTTP_201_CREATED,
    summary="Label a grasp with a task; the label reaches every grasp of its lineage",
)
def label_grasp(grasp_id: GraspId, body: LabelCreate, db: SessionFactoryDep) -> LabelCreated:
    with db() as session:
        with session.begin():
            label = store.add_grasp_label(session, grasp_id, body.name)
            return _created(session, label)


@router.get(
    "/v1/grasps/{grasp_id}/labels",
    response_model=list[LabelOut],
    summary="Labels a grasp carries, direct and propagated (with their origin)",
)
def grasp_labels(grasp_id: GraspId, db: ReadSessionFactoryDep) -> list[LabelOut]:
    with db() as session:
        return [label_out(x) for x in store.labels_of_grasp(session, grasp_id)]


@router.post(
    "/v1/clusters/{cluster_id}/labels",
    response_model=LabelCreated,
    status_code=status.HTTP_201_CREATED,
    summary="Label a cluster with an affordance; its segments' grasps carry it",
)
def label_cluster(cluster_id: ClusterId, body: LabelCreate, db: SessionFactoryDep) -> LabelCreated:
    with db() as session:
        with session.begin():
            label = store.add_cluster_label(session, cluster_id, body.name)
            return _created(session, label)


@router.get(
    "/v1/clusters/{cluster_id}/labels",
    response_model=list[LabelOut],
    summary="Affordance labels of a cluster",
)
def cluster_labels(cluster_id: ClusterId, db: ReadSessionFactoryDep) -> list[LabelOut]:
    with db() as session:
        return [label_out(x) for x in store.labels_of_cluster(session, cluster_id)]


@router.delete(
    "/v1/labels/{label_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    summary="Remove a direct label and everything it propagated",
    responses={409: {"description": "a propagated label: remove its origin instead"}},
)
def remove(label_id: LabelId, db: SessionFactoryDep) -> Response:
    with db() as session:
        with session.begin():
            store.remove_label(session, label_id)
        return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/v1/labels", response_model=Page[LabelOut], summary="List labels")
def list_labels(
    db: ReadSessionFactoryDep,
    settings: SettingsDep,
    name: Annotated[LabelName | None, Query()] = None,
    kind: Annotated[Literal["task", "affordance"] | None, Query()] = None,
    target: Annotated[Literal["grasp", "cluster"] | None, Query()] = None,
    direct_only: Annotated[bool, Query(description="omit propagated copies")] = True,
    limit: Annotated[PageSize, Query()] = 50,
    cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None,
) -> Page[LabelOut]:
    after_id = decode_id_cursor(cursor)
    with db() as session:
        limit = min(limit, settings.page_limit)
        rows = store.list_labels(
            session,
            name=name,
            kind=LabelKind(kind) if kind else None,
            target=LabelTarget(target) if target else None,
            direct_only=direct_only,
            limit=limit + 1,
            after_id=after_id,
        )
        more = len(rows) > limit
        rows = rows[:limit]
        return Page(
            items=[label_out(x) for x in rows], next_cursor=str(rows[-1].id) if more else None
        )
