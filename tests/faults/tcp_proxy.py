"""`python tcp_proxy.py LISTEN_PORT TARGET_PORT`: forward loopback TCP connections to another loopback port.

The fault tests put it between the farm and moto's S3 server: killing it makes the S3 endpoint refuse
connections (an outage) while moto keeps every object; starting it again on the same port ends the outage.
"""

from __future__ import annotations

import asyncio
import sys

HOST = "127.0.0.1"
BUFFER_BYTES = 64 * 1024


async def pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(BUFFER_BYTES):
            writer.write(data)
            await writer.drain()
    except (ConnectionError, asyncio.CancelledError):
        pass
    finally:
        writer.close()


async def serve(listen_port: int, target_port: int) -> None:
    async def handle(client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        try:
            target_reader, target_writer = await asyncio.open_connection(HOST, target_port)
        except OSError:
            client_writer.close()
            return
        await asyncio.gather(pipe(client_reader, target_writer), pipe(target_reader, client_writer))

    server = await asyncio.start_server(handle, HOST, listen_port, reuse_address=True)
    print(f"forwarding {HOST}:{listen_port} -> {HOST}:{target_port}", flush=True)
    async with server:
        await server.serve_forever()


if __name__ == "__main__":
    asyncio.run(serve(int(sys.argv[1]), int(sys.argv[2])))
