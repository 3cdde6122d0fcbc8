"""Create the farm's S3 bucket if it does not exist yet: the one-shot `create-bucket` service of docker-compose.yml.

    python deploy/create_bucket.py          # settings from the same LENS_* variables the API reads

The bucket is the one named by `LENS_STORAGE_URL` (`s3://bucket/prefix`), on `LENS_S3_ENDPOINT_URL`, with the
credentials of boto3's usual chain (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`). It waits up to
`--wait-s` seconds for the endpoint to answer (a 4xx refusal fails at once), and exits 0 when the bucket exists
(created now or before), 1 with the reason otherwise. Running it again is harmless.
"""

from __future__ import annotations

import argparse
import sys
import time
from urllib.parse import urlparse

DEFAULT_WAIT_S = 60.0
RETRY_PAUSE_S = 1.0


def bucket_of(storage_url: str) -> str:
    """The bucket of `s3://bucket/prefix`; ValueError naming LENS_STORAGE_URL for anything else."""
    parsed = urlparse(storage_url)
    if parsed.scheme != "s3" or not parsed.netloc:
        raise ValueError(f"LENS_STORAGE_URL: expected s3://bucket/prefix, got {storage_url!r}")
    return parsed.netloc


def ensure_bucket(client, bucket: str) -> bool:
    """Create `bucket` unless it exists; True when this call created it."""
    from botocore.exceptions import ClientError

    try:
        client.head_bucket(Bucket=bucket)
        return False
    except ClientError as exc:
        if exc.response.get("Error", {}).get("Code") not in ("404", "NoSuchBucket", "NotFound"):
            raise
    try:
        client.create_bucket(Bucket=bucket)
    except ClientError as exc:
        if exc.response.get("Error", {}).get("Code") in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
            return False  # another run created it in between
        raise
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="create_bucket.py", description=__doc__.splitlines()[0])
    parser.add_argument("--wait-s", type=float, default=DEFAULT_WAIT_S,
                        help="how long to wait for the S3 endpoint, seconds (default %(default)s)")
    args = parser.parse_args(argv)

    import boto3
    from botocore.exceptions import BotoCoreError, ClientError

    from services.settings import load_settings
    from services.storage.s3 import s3_client_config

    settings = load_settings()
    try:
        bucket = bucket_of(settings.resolved_storage_url)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 1
    client = boto3.session.Session().client(
        "s3", endpoint_url=settings.s3_endpoint_url, region_name=settings.s3_region, config=s3_client_config()
    )
    deadline = time.monotonic() + args.wait_s
    while True:
        try:
            created = ensure_bucket(client, bucket)
            break
        except (BotoCoreError, ClientError) as exc:
            status = exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) if isinstance(
                exc, ClientError) else 0
            if 400 <= status < 500 or time.monotonic() >= deadline:  # a refusal (bad credentials) will not pass
                print(f"bucket {bucket!r} at {settings.s3_endpoint_url or 'AWS'}: {exc}", file=sys.stderr)
                return 1
            time.sleep(RETRY_PAUSE_S)
    print(f"bucket {bucket!r} {'created' if created else 'already exists'} at {settings.s3_endpoint_url or 'AWS'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
