"""Alembic environment: runs on the connection `services.catalogue.db.migrate` passes in."""

from alembic import context

connection = context.config.attributes["connection"]
context.configure(
    connection=connection,
    target_metadata=None,
    render_as_batch=connection.dialect.name == "sqlite",  # ALTER TABLE emulated on SQLite
)
with context.begin_transaction():
    context.run_migrations()
