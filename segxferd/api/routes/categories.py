"""Categories: create, list, get (with counts and status); their clusters."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status
from sqlalchemy.exc import IntegrityError

from segxferd.api.convert import category_state_out, label_out
from segxferd.api.deps import ReadSessionFactoryDep, SessionFactoryDep, SettingsDep
from segxferd.api.ids import CategoryId, PageSize
from segxferd.api.schemas import CategoryCreate, CategoryOut, ClusterOut, Page
from segxferd.errors import CategoryExistsError
from segxferd.store.params import validate_category_params
from segxferd.store.queries import (
    category_clusters,
    category_rows,
    decode_id_cursor,
)
from segxferd.store.repo import create_category, get_category

router = APIRouter(prefix="/v1/categories", tags=["categories"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=CategoryOut,
    summary="Create a category",
    responses={
        409: {"description": "a category with that name exists"},
        422: {"description": "a parameter the jobs would refuse (the field named)"},
    },
)
def create(body: CategoryCreate, db: SessionFactoryDep) -> CategoryOut:
    validate_category_params(body.params)
    with db() as session:
        try:
            with session.begin():
                category = create_category(session, body.name, body.params)
                out = category_state_out(session, category)
        except IntegrityError as exc:  # the unique name: the one conflict a create can meet
            raise CategoryExistsError(body.name) from exc
        return out


@router.get("", response_model=Page[CategoryOut], summary="List categories")
def list_categories(
    db: ReadSessionFactoryDep,
    settings: SettingsDep,
    limit: Annotated[PageSize, Query()] = 50,
    cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None,
) -> Page[CategoryOut]:
    after_id = decode_id_cursor(cursor)
    with db() as session:
        rows, after = category_rows(
            session, limit=min(limit, settings.page_limit), after_id=after_id
        )
        return Page(
            items=[category_state_out(session, c) for c in rows],
            next_cursor=None if after is None else str(after),
        )


@router.get(
    "/{category_id}",
    response_model=CategoryOut,
    summary="Get a category with its status, counts and stages",
    description=(
        "stages says which of segmented, clustered and aligned are done, each with the job "
        "working on it (state, job_id, progress): a category is ready for grasps once "
        "clustered is done, while its alignment job may still run (interactive jobs are "
        "claimed before it)."
    ),
    responses={404: {"description": "no such category"}},
)
def get(category_id: CategoryId, db: ReadSessionFactoryDep) -> CategoryOut:
    with db() as session:
        category = get_category(session, category_id)
        return category_state_out(session, category)


@router.get(
    "/{category_id}/clusters",
    response_model=list[ClusterOut],
    summary="Clusters of a category: their segments and affordance labels",
)
def clusters(category_id: CategoryId, db: ReadSessionFactoryDep) -> list[ClusterOut]:
    with db() as session:
        get_category(session, category_id)
        return [
            ClusterOut(
                id=m.cluster.id,
                category_id=m.cluster.category_id,
                index=m.cluster.index,
                segment_ids=m.segment_ids,
                labels=[label_out(label) for label in m.labels],
            )
            for m in category_clusters(session, category_id)
        ]
