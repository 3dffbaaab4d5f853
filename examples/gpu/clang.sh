#!/usr/bin/env bash
# After call 2 (Warp installed): unpack warp-clang.so, which Warp's CPU kernels need, from the
# carried .warp-c folder. Part of call 2 when everything fits in one call's 64 MiB, else a call
# of its own right after it, carrying `.warp-c` alone.
[ -f .warp-c/warp-clang.so.xz ] || { echo ".warp-c/warp-clang.so.xz: not carried"; exit 1; }
[ -d /tmp/warp/site/warp/bin ] || { echo "Warp is not installed here: run call 2 first"; exit 1; }
python3 -c "import lzma, shutil; shutil.copyfileobj(lzma.open('.warp-c/warp-clang.so.xz'), open('/tmp/warp/site/warp/bin/warp-clang.so', 'wb'))"
