#!/usr/bin/env bash
# Random credentials and the router's access rules, into this folder (never committed):
#   credentials.txt     the router's dictionary, one "user:password" per line;
#   client-USER.json5   client.json5 with that user and password, for each user;
#   router.json5        router.template.json5 with who may say what: only the learner puts weights
#                       and acks, only the clusterer the cluster model, and actor-N only its own
#                       transitions and heartbeat (so it must run with --id N).
# Users: learner, clusterer and actor-1 … actor-N. Processes refuse a config that still holds
# client.json5's placeholder, so a run cannot go out with a password from the repository.
#   deploy/zenoh/gen-credentials.sh [--actors N]   (default 4)
set -euo pipefail
dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
actors=4
if [[ ${1:-} == --actors ]]; then actors=${2:?--actors needs a number}; fi
[[ $actors =~ ^[0-9]+$ && $actors -ge 1 ]] || { echo "--actors must be a positive number" >&2; exit 2; }
users=(learner clusterer)
for ((i = 1; i <= actors; i++)); do users+=("actor-$i"); done
umask 077
: > "$dir/credentials.txt"
for user in "${users[@]}"; do
  password=$(openssl rand -hex 24)
  echo "$user:$password" >> "$dir/credentials.txt"
  sed -e "s/user: \"actor\"/user: \"$user\"/" -e "s/GENERATE-ME-WITH-gen-credentials.sh/$password/" \
    "$dir/client.json5" > "$dir/client-$user.json5"
done

rule() { # ID FLOW MESSAGES KEYS
  printf '      { id: "%s", flows: ["%s"], messages: [%s], permission: "allow", key_exprs: [%s] },\n' "$@"
}
acl=$(mktemp)
trap 'rm -f "$acl"' EXIT
{
  echo '{'
  echo '    enabled: true,'
  echo '    default_permission: "deny",'
  echo '    rules: [' 
  # Everyone: find the run, see and send heartbeats.
  rule discover ingress '"query", "reply", "declare_subscriber", "declare_queryable"' '"ss/*/hello", "ss/*/heartbeat/**"'
  rule discover-out egress '"query", "reply", "declare_subscriber", "declare_queryable", "put"' '"ss/*/hello", "ss/*/heartbeat/**"'
  rule learner-in ingress '"put"' '"ss/*/weights", "ss/*/ack/*", "ss/*/heartbeat/learner/*"'
  rule learner-serves ingress '"declare_queryable", "reply"' '"ss/*/weights"'
  rule learner-asked egress '"query"' '"ss/*/weights"'
  rule clusterer-in ingress '"put"' '"ss/*/cluster_model", "ss/*/heartbeat/clusterer/*"'
  rule clusterer-serves ingress '"declare_queryable", "reply"' '"ss/*/cluster_model"'
  rule clusterer-asked egress '"query"' '"ss/*/cluster_model"'
  rule read-transitions ingress '"declare_subscriber"' '"ss/*/transitions/*"'
  rule get-transitions egress '"put"' '"ss/*/transitions/*"'
  rule actor-reads ingress '"declare_subscriber", "query"' '"ss/*/weights", "ss/*/cluster_model", "ss/*/ack/*"'
  rule actor-gets egress '"put", "reply"' '"ss/*/weights", "ss/*/cluster_model", "ss/*/ack/*"'
  for ((i = 1; i <= actors; i++)); do
    rule "actor-$i-puts" ingress '"put"' "\"ss/*/transitions/$i\", \"ss/*/heartbeat/actor/$i\""
  done
  echo '  ],'
  echo '  subjects: ['
  for user in "${users[@]}"; do printf '    { id: "%s", usernames: ["%s"] },\n' "$user" "$user"; done
  echo '  ],'
  echo '  policies: ['
  all=$(printf '"%s", ' "${users[@]}")
  echo "    { rules: [\"discover\", \"discover-out\"], subjects: [${all%, }] },"
  echo '    { rules: ["learner-in", "learner-serves", "learner-asked", "read-transitions", "get-transitions"], subjects: ["learner"] },'
  echo '    { rules: ["clusterer-in", "clusterer-serves", "clusterer-asked", "read-transitions", "get-transitions"], subjects: ["clusterer"] },'
  for ((i = 1; i <= actors; i++)); do
    echo "    { rules: [\"actor-reads\", \"actor-gets\", \"actor-$i-puts\"], subjects: [\"actor-$i\"] },"
  done
  echo '  ],'
  echo '  }'
} > "$acl"
# The template's placeholder line becomes the rules (keys: proto/src/keys.rs).
awk -v acl="$acl" '/"@ACCESS_CONTROL@"/ { printf "  access_control: "; while ((getline line < acl) > 0) print line; print "  ,"; next } { print }' \
  "$dir/router.template.json5" > "$dir/router.json5"
echo "wrote $dir/credentials.txt, router.json5 and client-{$(IFS=,; echo "${users[*]}")}.json5"
