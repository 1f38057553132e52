-- The members of an ensemble (process levee-fragility): each member is an ordinary
-- levee-failure job; this table ties it to its parent job and gives its place.
CREATE TABLE ensemble_members (
    member_id     TEXT PRIMARY KEY NOT NULL,
    parent_id     TEXT NOT NULL,
    member_index  INTEGER NOT NULL
);
CREATE INDEX ensemble_members_parent ON ensemble_members (parent_id, member_index);
