#!/usr/bin/env bash
# Random credentials for the router's user/password check, into this folder (never committed):
# credentials.txt (the router's dictionary, one "user:password" per line) and client-USER.json5
# for each user, client.json5 with the placeholder password replaced. Processes refuse a config
# that still holds the placeholder, so a run cannot go out with a password from the repository.
#   deploy/zenoh/gen-credentials.sh [USER…]   (default: learner clusterer actor)
set -euo pipefail
dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
users=("$@")
[[ ${#users[@]} -gt 0 ]] || users=(learner clusterer actor)
umask 077
: > "$dir/credentials.txt"
for user in "${users[@]}"; do
  [[ $user =~ ^[A-Za-z0-9_-]+$ ]] || { echo "user '$user': letters, digits, - and _ only" >&2; exit 2; }
  password=$(openssl rand -hex 24)
  echo "$user:$password" >> "$dir/credentials.txt"
  sed -e "s/user: \"actor\"/user: \"$user\"/" -e "s/GENERATE-ME-WITH-gen-credentials.sh/$password/" \
    "$dir/client.json5" > "$dir/client-$user.json5"
done
echo "wrote $dir/credentials.txt and client-{$(IFS=,; echo "${users[*]}")}.json5"
