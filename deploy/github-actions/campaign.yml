# A campaign on GitHub Actions: the image built once (deploy/Dockerfile), four matrix jobs
# each running one shard (`--shard M/4`), and a merge job. Copy to .github/workflows/ to use.
name: campaign
on:
  workflow_dispatch:
  schedule:
    - cron: "0 2 * * 1"
jobs:
  image:
    runs-on: ubuntu-24.04
    steps:
      - uses: actions/checkout@v4
      - run: docker build -f deploy/Dockerfile -t amb-hil:ci .
      - run: docker save amb-hil:ci | gzip > amb-hil.tar.gz
      - uses: actions/upload-artifact@v4
        with:
          name: image
          path: amb-hil.tar.gz
          retention-days: 1
  shard:
    needs: image
    runs-on: ubuntu-24.04
    strategy:
      fail-fast: false
      matrix:
        shard: [1, 2, 3, 4]
    steps:
      - uses: actions/download-artifact@v4
        with:
          name: image
      - run: gunzip -c amb-hil.tar.gz | docker load
      - name: campaign shard ${{ matrix.shard }}/4
        run: >-
          docker run --rm -v "$PWD/results:/results" amb-hil:ci
          campaign scenarios/campaigns/faults_all.toml -j 2 --allow-failures
          --shard ${{ matrix.shard }}/4 --out /results/shard-${{ matrix.shard }}
      - uses: actions/upload-artifact@v4
        with:
          name: shard-${{ matrix.shard }}
          path: results/shard-${{ matrix.shard }}
  merge:
    needs: shard
    if: always()
    runs-on: ubuntu-24.04
    steps:
      - uses: actions/download-artifact@v4
        with:
          pattern: "*"
          path: artifacts
      - run: gunzip -c artifacts/image/amb-hil.tar.gz | docker load
      - name: merge
        run: >-
          docker run --rm -v "$PWD/artifacts:/results" amb-hil:ci
          merge /results/shard-1 /results/shard-2 /results/shard-3 /results/shard-4
          --out /results/merged
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: merged
          path: artifacts/merged
