# Copyright 2026 imu_bridge developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Where the database writer stores samples: SQLite or PostgreSQL, one schema, no ROS here.

A store takes rows (tuples in the order of :data:`IMU_COLUMNS` and :data:`TEMPERATURE_COLUMNS`)
and writes each call in one transaction; a row whose ``(stream, stamp_ns)`` is already stored is
skipped, so writing a batch twice stores it once. A failure that may pass (a locked file, a full
disk, a lost connection) raises :class:`StoreError` and leaves nothing half written: the caller
keeps the batch and tries again. A database this writer did not create, or whose schema version
it does not know, raises :class:`SchemaError` at open. docs/database.md documents the schema.
"""

from dataclasses import dataclass
from itertools import chain
import os
from pathlib import Path
import sqlite3
from typing import Optional, Sequence, Tuple
from urllib.parse import unquote, urlsplit

SCHEMA_VERSION = 1
SYNCHRONOUS = ('off', 'normal', 'full')
ROWS_PER_STATEMENT = 500        # SQLite: 7,000 parameters (fewer where its limit is lower)

IMU_COLUMNS = ('stream', 'stamp_ns', 'frame_id', 'ax', 'ay', 'az', 'gx', 'gy', 'gz',
               'qx', 'qy', 'qz', 'qw', 'received_ns')
TEMPERATURE_COLUMNS = ('stream', 'stamp_ns', 'frame_id', 'celsius', 'variance', 'received_ns')

# One definition for both back ends: {real} and {key} are each dialect's words. A primary key
# (stream, stamp_ns) is the uniqueness and the index of "one stream over a time range" at once.
_TABLES = """
CREATE TABLE imu (
    stream text NOT NULL, stamp_ns bigint NOT NULL, frame_id text NOT NULL,
    ax {real} NOT NULL, ay {real} NOT NULL, az {real} NOT NULL,
    gx {real} NOT NULL, gy {real} NOT NULL, gz {real} NOT NULL,
    qx {real}, qy {real}, qz {real}, qw {real},
    received_ns bigint NOT NULL,
    PRIMARY KEY (stream, stamp_ns)){key};
CREATE TABLE temperature (
    stream text NOT NULL, stamp_ns bigint NOT NULL, frame_id text NOT NULL,
    celsius {real} NOT NULL, variance {real} NOT NULL, received_ns bigint NOT NULL,
    PRIMARY KEY (stream, stamp_ns)){key};
CREATE TABLE imu_bridge_schema (version integer NOT NULL);
INSERT INTO imu_bridge_schema (version) VALUES ({version});
"""

ImuRow = Tuple  # (stream, stamp_ns, frame_id, ax, ay, az, gx, gy, gz, qx, qy, qz, qw, received_ns)
TemperatureRow = Tuple  # (stream, stamp_ns, frame_id, celsius, variance, received_ns)


class StoreError(RuntimeError):
    """A write failed and may succeed later (locked, full, unreachable): keep the batch, retry."""


class SchemaError(RuntimeError):
    """The database holds tables this writer did not make, or a schema version it does not know."""


@dataclass(frozen=True)
class DatabaseUrl:
    """A parsed ``database.url``: ``sqlite:///path`` or ``postgresql://user@host:port/db``."""

    kind: str                 # 'sqlite' or 'postgresql'
    path: str = ''            # sqlite: the file
    host: str = ''
    port: int = 5432
    user: str = ''
    dbname: str = ''

    def __str__(self) -> str:
        """Return the URL as the log and diagnostics show it (it never holds a password)."""
        if self.kind == 'sqlite':
            return f'sqlite://{self.path}'
        user = f'{self.user}@' if self.user else ''
        return f'postgresql://{user}{self.host}:{self.port}/{self.dbname}'


def parse_url(url: str, default_sqlite: str = '') -> DatabaseUrl:
    """
    Parse ``database.url``; an empty URL is SQLite at ``default_sqlite``.

    :raises ValueError: for another scheme, a URL without a database, or one with a password
        (a parameter can be read by anyone on the ROS graph: use ``database.password_file``).
    """
    if not url:
        if not default_sqlite:
            raise ValueError('database.url is empty and there is no default file')
        return DatabaseUrl('sqlite', path=str(default_sqlite))
    parts = urlsplit(url)
    if parts.scheme == 'sqlite':
        # sqlite:///abs/path (or sqlite:////abs/path) is an absolute path, sqlite://rel/path
        # one relative to the working directory.
        path = url[len('sqlite://'):]
        if path.startswith('//'):
            path = path[1:]
        if path in ('', '/'):
            raise ValueError(f'database.url {url!r} names no file')
        return DatabaseUrl('sqlite', path=path)
    if parts.scheme in ('postgresql', 'postgres'):
        if parts.password is not None:
            raise ValueError('database.url holds a password, which anyone on the ROS graph can '
                             'read: put it in database.password_file')
        dbname = unquote(parts.path.lstrip('/'))
        if not dbname:
            raise ValueError(f'database.url {redact(url)!r} names no database')
        try:
            port = parts.port or 5432
        except ValueError:
            raise ValueError(f'database.url {redact(url)!r} has a bad port') from None
        return DatabaseUrl('postgresql', host=parts.hostname or 'localhost', port=port,
                           user=unquote(parts.username or ''), dbname=dbname)
    raise ValueError(f'database.url must start with sqlite:// or postgresql://, not '
                     f'{redact(url)!r}')


def redact(url: str) -> str:
    """Return ``url`` with any password replaced by ``***``."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f':{parts.password}@', ':***@', 1)
    return parts._replace(netloc=netloc).geturl()


def open_store(url: DatabaseUrl, password: str = '', synchronous: str = 'normal',
               connect_timeout_s: float = 5.0):
    """
    Open the database ``url`` and create or check its schema.

    :raises SchemaError: for a database this writer cannot write.
    :raises StoreError: when it cannot be opened now (unreachable, locked, unwritable).
    """
    if synchronous not in SYNCHRONOUS:
        raise ValueError(f'synchronous must be one of {", ".join(SYNCHRONOUS)}, not '
                         f'{synchronous!r}')
    if url.kind == 'sqlite':
        return SqliteStore(url, synchronous)
    return PostgresStore(url, password, synchronous, connect_timeout_s)


def _refuse_foreign(url: DatabaseUrl, tables: Sequence[str], version: Optional[int]) -> None:
    if version is not None and version != SCHEMA_VERSION:
        raise SchemaError(f'{url} has imu_bridge schema version {version}; this writer knows '
                          f'version {SCHEMA_VERSION} only: use a writer of that version, or '
                          'another database')
    ours = {'imu', 'temperature'} & set(tables)
    if version is None and ours:
        raise SchemaError(f'{url} already has table(s) {", ".join(sorted(ours))} that this '
                          'writer did not create (no imu_bridge_schema table): use another '
                          'database')


class _Inserts:
    """``INSERT OR IGNORE`` of up to :data:`ROWS_PER_STATEMENT` rows into one SQLite table."""

    def __init__(self, table: str, columns: int, variable_limit: int) -> None:
        self._columns = columns
        self._table = table
        self._rows = max(1, min(ROWS_PER_STATEMENT, variable_limit // columns))
        self._sql: dict = {}

    def _statement(self, rows: int) -> str:
        sql = self._sql.get(rows)
        if sql is None:
            one = '(' + ', '.join('?' * self._columns) + ')'
            sql = self._sql[rows] = \
                f'INSERT OR IGNORE INTO {self._table} VALUES ' + ', '.join([one] * rows)
        return sql

    def write(self, db: sqlite3.Connection, rows: Sequence[Tuple]) -> int:
        """
        Insert ``rows``; return how many were new.

        A last part of fewer rows is padded to a power of two with copies of its last row
        (ignored as stored already): a few statement sizes, so that SQLite's statement cache
        keeps them, rather than one of up to 500 rows for every length a commit may have.
        """
        new = 0
        step = self._rows
        columns = self._columns
        for i in range(0, len(rows), step):
            part = rows[i:i + step]
            if any(len(row) != columns for row in part):
                raise sqlite3.ProgrammingError(f'a row for {self._table} without its '
                                               f'{columns} values')
            n = len(part)
            if n < step:
                n = min(step, 1 << (n - 1).bit_length())
                part = list(part) + [part[-1]] * (n - len(part))
            new += db.execute(self._statement(n), list(chain.from_iterable(part))).rowcount
        return new


class SqliteStore:
    """Samples in an SQLite file, in WAL mode so that other processes read while it writes."""

    def __init__(self, url: DatabaseUrl, synchronous: str = 'normal') -> None:
        self.url = url
        path = Path(url.path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # Autocommit mode: transactions are the explicit BEGIN IMMEDIATE ... COMMIT below.
            # A short busy timeout: a file locked by another process is retried by the caller,
            # with backoff, rather than blocking the commit thread for long.
            self._db = sqlite3.connect(str(path), isolation_level=None, timeout=0.2,
                                       check_same_thread=False)
        except (OSError, sqlite3.Error) as exc:
            raise StoreError(f'cannot open {url}: {exc}') from exc
        try:
            mode = self._db.execute('PRAGMA journal_mode=WAL').fetchone()[0]
            if mode != 'wal':
                raise StoreError(f'{url}: WAL mode refused (journal mode stays {mode})')
            self._db.execute(f'PRAGMA synchronous={synchronous.upper()}')
            self._check_schema()
        except sqlite3.Error as exc:
            self._db.close()
            raise StoreError(f'{url}: {exc}') from exc
        except SchemaError:
            self._db.close()
            raise
        # Many rows a statement: sqlite3 lets go of the GIL around each statement's step, and
        # with executemany that is each row, which the receiving thread then holds for up to a
        # switch interval (5 ms): 230-2,464 rows/s, measured, against 36,000-43,000 this way.
        limit = self._db.getlimit(sqlite3.SQLITE_LIMIT_VARIABLE_NUMBER)
        self._imu = _Inserts('imu', len(IMU_COLUMNS), limit)
        self._temperature = _Inserts('temperature', len(TEMPERATURE_COLUMNS), limit)

    def _check_schema(self) -> None:
        tables = [row[0] for row in self._db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")]
        version = None
        if 'imu_bridge_schema' in tables:
            version = self._db.execute('SELECT max(version) FROM imu_bridge_schema').fetchone()[0]
        _refuse_foreign(self.url, tables, version)
        if 'imu_bridge_schema' not in tables:
            script = _TABLES.format(real='REAL', key=' WITHOUT ROWID', version=SCHEMA_VERSION)
            self._db.executescript(f'BEGIN IMMEDIATE; {script} COMMIT;')

    def write(self, imu: Sequence[ImuRow], temperature: Sequence[TemperatureRow] = ()) -> int:
        """
        Store the rows in one transaction; return how many were new (the rest were stored before).

        :raises StoreError: nothing of this call was stored.
        """
        db = self._db
        try:
            db.execute('BEGIN IMMEDIATE')
            try:
                new = self._imu.write(db, imu) + self._temperature.write(db, temperature)
                db.execute('COMMIT')
            except BaseException:
                if db.in_transaction:
                    db.execute('ROLLBACK')
                raise
        except sqlite3.Error as exc:
            raise StoreError(f'{self.url}: {exc}') from exc
        return new

    def close(self) -> None:
        """Close the file (the WAL is checkpointed into it)."""
        self._db.close()


class PostgresStore:
    """Samples in PostgreSQL, written by binary COPY; reconnects after a lost connection."""

    def __init__(self, url: DatabaseUrl, password: str = '', synchronous: str = 'normal',
                 connect_timeout_s: float = 5.0) -> None:
        import psycopg          # only where PostgreSQL is used: SQLite users need not have it
        self._psycopg = psycopg
        self.url = url
        self._connect_args = {'host': url.host, 'port': url.port, 'dbname': url.dbname,
                              'connect_timeout': max(1, round(connect_timeout_s)),
                              'application_name': 'imu_bridge db_writer'}
        if url.user:
            self._connect_args['user'] = url.user
        if password:
            self._connect_args['password'] = password
        # synchronous_commit: off answers before the WAL is flushed (a server crash loses the
        # last few hundred ms, never consistency); normal and full wait for the flush.
        self._synchronous = 'off' if synchronous == 'off' else 'on'
        self._conn = None
        self._connect()
        self._check_schema()

    def _connect(self) -> None:
        try:
            self._conn = self._psycopg.connect(autocommit=True, **self._connect_args)
            self._conn.execute(f'SET synchronous_commit = {self._synchronous}')
            for table in ('imu', 'temperature'):
                self._conn.execute(f'CREATE TEMP TABLE IF NOT EXISTS incoming_{table} '
                                   f'(LIKE {table}) ON COMMIT DELETE ROWS')
        except self._psycopg.errors.UndefinedTable:
            pass    # a new database: the temporary tables follow the schema
        except self._psycopg.Error as exc:
            self._drop()
            raise StoreError(f'cannot connect to {self.url}: {_first_line(exc)}') from exc

    def _drop(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except self._psycopg.Error:
                pass

    def _check_schema(self) -> None:
        psycopg = self._psycopg
        try:
            tables = [row[0] for row in self._conn.execute(
                'SELECT tablename FROM pg_tables WHERE schemaname = current_schema()')]
            version = None
            if 'imu_bridge_schema' in tables:
                version = self._conn.execute(
                    'SELECT max(version) FROM imu_bridge_schema').fetchone()[0]
                _refuse_foreign(self.url, tables, version)
            else:
                _refuse_foreign(self.url, tables, None)
                with self._conn.transaction():
                    self._conn.execute(_TABLES.format(
                        real='double precision', key='', version=SCHEMA_VERSION))
                self._drop()
                self._connect()     # and its temporary tables, now that the schema exists
        except psycopg.Error as exc:
            self._drop()
            raise StoreError(f'{self.url}: {_first_line(exc)}') from exc

    def write(self, imu: Sequence[ImuRow], temperature: Sequence[TemperatureRow] = ()) -> int:
        """
        Store the rows in one transaction; return how many were new (the rest were stored before).

        The rows are copied (binary COPY) into a temporary table and inserted from there with
        ON CONFLICT DO NOTHING: COPY alone would fail the whole batch on one duplicate.

        :raises StoreError: nothing of this call was stored; the next call reconnects.
        """
        psycopg = self._psycopg
        if self._conn is None or self._conn.closed:
            self._connect()
        conn = self._conn
        new = 0
        try:
            with conn.transaction():
                with conn.cursor() as cur:
                    for table, columns, rows in (('imu', IMU_COLUMNS, imu),
                                                 ('temperature', TEMPERATURE_COLUMNS,
                                                  temperature)):
                        if not rows:
                            continue
                        names = ', '.join(columns)
                        with cur.copy(f'COPY incoming_{table} ({names}) FROM STDIN '
                                      '(FORMAT BINARY)') as copy:
                            copy.set_types(pg_types(columns))
                            write_row = copy.write_row
                            for row in rows:
                                write_row(row)
                        cur.execute(f'INSERT INTO {table} SELECT * FROM incoming_{table} '
                                    'ON CONFLICT DO NOTHING')
                        new += cur.rowcount
        except psycopg.Error as exc:
            if conn.closed or conn.broken:
                self._drop()
            raise StoreError(f'{self.url}: {_first_line(exc)}') from exc
        return new

    def close(self) -> None:
        """Close the connection."""
        self._drop()


def pg_types(columns: Sequence[str]) -> list:
    """Return the PostgreSQL types of ``columns`` for a binary COPY."""
    return ['text' if c in ('stream', 'frame_id') else 'int8' if c.endswith('_ns')
            else 'float8' for c in columns]


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def default_sqlite_path(environ=os.environ) -> str:
    """Return the default database file: ``$ROS_HOME/imu_bridge/imu.sqlite3`` (``~/.ros``)."""
    home = environ.get('ROS_HOME') or os.path.join(os.path.expanduser('~'), '.ros')
    return os.path.join(home, 'imu_bridge', 'imu.sqlite3')
