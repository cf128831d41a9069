# Sourced by scripts that start sea-serve in the background on port 0 (--http-addr and
# --grpc-addr 127.0.0.1:0, or SEA_HTTP_ADDR/SEA_GRPC_ADDR) with its JSON log (SEA_LOG_FORMAT=json)
# on stderr in a file. Bash.

# sea_ready PID LOG [SECONDS]: waits until the server has logged the addresses it listens on
# and its /readyz answers 200; sets $http and $grpc ("127.0.0.1:PORT"). Fails at once, with
# the log, when PID exits first; after SECONDS (120) when it is not ready by then.
sea_ready() {
  local pid=$1 log=$2 limit=$((SECONDS + ${3:-120}))
  http="" grpc=""
  while [[ -z $http ]] || ! curl -fs --max-time 2 -o /dev/null "http://$http/readyz"; do
    kill -0 "$pid" 2>/dev/null || { sea_fail "$log" "sea-serve exited before it was ready"; return 1; }
    ((SECONDS < limit)) || { sea_fail "$log" "sea-serve not ready after ${3:-120} s"; return 1; }
    sleep 0.1
    http=$(sed -n 's/.*"http_addr":"\([^"]*\)".*/\1/p' "$log" | head -1)
    grpc=$(sed -n 's/.*"grpc_addr":"\([^"]*\)".*/\1/p' "$log" | head -1)
  done
}

# sea_fail LOG MESSAGE: prints MESSAGE and the server's log to stderr; returns 1.
sea_fail() {
  echo "$2; the server's log ($1):" >&2
  cat "$1" >&2
  return 1
}
