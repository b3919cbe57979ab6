// Usage: node tests/js/validate_gltf.mjs FILE.glb|FILE.gltf
// Prints the Khronos glTF-Validator's JSON report on stdout (issues.numErrors,
// numWarnings, numInfos, numHints and messages). Exit status 0 when the report
// could be produced (whatever it says), 2 on usage or I/O errors.
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import { createRequire } from 'node:module';

const require = createRequire(import.meta.url);
const validator = require('gltf-validator');

const file = process.argv[2];
if (!file) {
  console.error('usage: node validate_gltf.mjs FILE');
  process.exit(2);
}

try {
  const bytes = new Uint8Array(await readFile(file));
  const dir = path.dirname(path.resolve(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 0, // unlimited
    externalResourceFunction: async (uri) =>
      new Uint8Array(await readFile(path.resolve(dir, decodeURIComponent(uri)))),
  });
  process.stdout.write(JSON.stringify(report, null, 2) + '\n');
} catch (err) {
  console.error(`validate_gltf: ${err && err.message ? err.message : err}`);
  process.exit(2);
}
