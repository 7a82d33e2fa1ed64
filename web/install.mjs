// Copy the parts of three.js the page imports from node_modules into service/static/vendor/three/
// (same layout as the npm package, so the addons' relative imports resolve). Run after `npm ci`;
// the API then serves them from its static folder: no CDN, no network at run time.
import { copyFileSync, mkdirSync, readFileSync, rmSync, writeFileSync } from 'node:fs';
import { dirname, join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const src = join(here, 'node_modules', 'three');
const dest = resolve(here, '..', 'service', 'static', 'vendor', 'three');
const entries = [
  'build/three.module.js',
  'examples/jsm/controls/OrbitControls.js',
  'examples/jsm/loaders/GLTFLoader.js',
];

// Follow relative imports (three.module.js -> three.core.js, GLTFLoader -> utils/...).
const files = new Set();
const pending = [...entries];
while (pending.length) {
  const rel = pending.pop();
  if (files.has(rel)) continue;
  files.add(rel);
  const text = readFileSync(join(src, rel), 'utf8');
  for (const m of text.matchAll(/(?:import|export)[^'"]*?from\s*['"](\.{1,2}\/[^'"]+)['"]/g)) {
    pending.push(join(dirname(rel), m[1]));
  }
}
rmSync(dest, { recursive: true, force: true });
for (const rel of [...files, 'LICENSE']) {
  mkdirSync(dirname(join(dest, rel)), { recursive: true });
  copyFileSync(join(src, rel), join(dest, rel));
}
const version = JSON.parse(readFileSync(join(src, 'package.json'), 'utf8')).version;
writeFileSync(join(dest, 'VERSION'), `${version}\n`);
console.log(`three ${version}: ${files.size} files -> ${dest}`);
