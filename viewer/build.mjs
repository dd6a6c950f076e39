// Bundles src/main.ts and copies the page into the folder the service serves at /viewer/.
import { copyFile, mkdir } from "node:fs/promises";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import { build } from "esbuild";

const here = dirname(fileURLToPath(import.meta.url));
const out = join(here, "..", "service", "api", "static");

await mkdir(out, { recursive: true });
await build({
  entryPoints: [join(here, "src", "main.ts")],
  outfile: join(out, "app.js"),
  bundle: true,
  format: "esm",
  minify: true,
  sourcemap: true,
  target: "es2020",
  logLevel: "info",
});
await copyFile(join(here, "index.html"), join(out, "index.html"));
await copyFile(join(here, "src", "style.css"), join(out, "style.css"));
