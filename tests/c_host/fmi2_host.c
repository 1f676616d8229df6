/*
 * A minimal FMI 2.0 co-simulation host, loading FMUs the way third-party C tools do:
 * dlopen(RTLD_NOW | RTLD_LOCAL) of binaries/linux64/<id>.so in a process with no Python.
 * Compiled and run by tests/test_c_host.py.
 *
 * Usage: fmi2_host JOBFILE [CYCLES [noinit]]
 *
 * JOBFILE: one item per line, several FMUs per file (all loaded into this one process):
 *   fmu <unzipped folder> <modelIdentifier> <guid> <stop time> <step size>
 *   real <vr> <v0> [<v1> ...] | integer <vr> <v0> [<v1> ...] | string <vr> <text>
 *                      set before initialisation (v0), and (real, integer) before step k
 *                      (k = 0, 1, ...) to v_k, the last value held once the list ends
 *   out real <vr> | out integer <vr>   printed after initialisation and after each step
 *
 * Without CYCLES every FMU runs twice (instantiate, setup, init, steps, get, terminate, free)
 * and each output row is printed as "OUT <id> <run> <time> <values...>" with %.17g.
 * With CYCLES every FMU goes through that many instantiate/init/1 step/terminate/free cycles
 * (with noinit: instantiate/setup/enter initialisation/set/free) without printing rows, and
 * "RSS <id> <cycle> <kB>" is printed after cycle 1, 10% and 100%.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MAX_ITEMS 256

typedef struct {
    char dir[4096], id[256], guid[256];
    double stop, step;
    int n_set, n_out;
    struct { char kind; unsigned vr; char *text; double *values; int n; } set[MAX_ITEMS];
    struct { char kind; unsigned vr; } out[MAX_ITEMS];
} Job;

typedef struct {
    void *lib;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter_init;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2DoStepTYPE *do_step;
    fmi2TerminateTYPE *terminate;
    fmi2SetRealTYPE *set_real;
    fmi2SetIntegerTYPE *set_integer;
    fmi2SetStringTYPE *set_string;
    fmi2GetRealTYPE *get_real;
    fmi2GetIntegerTYPE *get_integer;
} Api;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String format, ...) {
    va_list args;
    (void)env;
    fprintf(stderr, "LOG [%s] %d %s: ", name, (int)status, category ? category : "");
    va_start(args, format);
    vfprintf(stderr, format, args);
    va_end(args);
    fputc('\n', stderr);
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void die(const char *format, ...) {
    va_list args;
    va_start(args, format);
    fputs("HOST ERROR: ", stderr);
    vfprintf(stderr, format, args);
    fputc('\n', stderr);
    va_end(args);
    exit(2);
}

#define LOAD(field, name) \
    if (!(api->field = (void *)dlsym(api->lib, name))) die("%s: no symbol %s", path, name)

static void load(Api *api, const Job *job) {
    char path[8192];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", job->dir, job->id);
    api->lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!api->lib) die("dlopen: %s", dlerror());
    LOAD(instantiate, "fmi2Instantiate");
    LOAD(free_instance, "fmi2FreeInstance");
    LOAD(setup, "fmi2SetupExperiment");
    LOAD(enter_init, "fmi2EnterInitializationMode");
    LOAD(exit_init, "fmi2ExitInitializationMode");
    LOAD(do_step, "fmi2DoStep");
    LOAD(terminate, "fmi2Terminate");
    LOAD(set_real, "fmi2SetReal");
    LOAD(set_integer, "fmi2SetInteger");
    LOAD(set_string, "fmi2SetString");
    LOAD(get_real, "fmi2GetReal");
    LOAD(get_integer, "fmi2GetInteger");
}

static void check(fmi2Status status, const Job *job, const char *what) {
    if (status != fmi2OK) die("%s: %s returned %d", job->id, what, (int)status);
}

/* Inputs before step k (k = 0 also before initialisation). */
static void set_inputs(const Api *api, fmi2Component c, const Job *job, long k, int with_strings) {
    for (int i = 0; i < job->n_set; i++) {
        fmi2ValueReference vr = job->set[i].vr;
        double v = job->set[i].n ? job->set[i].values[k < job->set[i].n ? k : job->set[i].n - 1] : 0.0;
        if (job->set[i].kind == 'r') {
            fmi2Real x = v;
            check(api->set_real(c, &vr, 1, &x), job, "fmi2SetReal");
        } else if (job->set[i].kind == 'i') {
            fmi2Integer x = (fmi2Integer)v;
            check(api->set_integer(c, &vr, 1, &x), job, "fmi2SetInteger");
        } else if (with_strings) {
            fmi2String text = job->set[i].text;
            check(api->set_string(c, &vr, 1, &text), job, "fmi2SetString");
        }
    }
}

static void print_row(const Api *api, fmi2Component c, const Job *job, int run, double t) {
    printf("OUT %s %d %.17g", job->id, run, t);
    for (int i = 0; i < job->n_out; i++) {
        fmi2ValueReference vr = job->out[i].vr;
        if (job->out[i].kind == 'r') {
            fmi2Real v;
            check(api->get_real(c, &vr, 1, &v), job, "fmi2GetReal");
            printf(" %.17g", v);
        } else {
            fmi2Integer v;
            check(api->get_integer(c, &vr, 1, &v), job, "fmi2GetInteger");
            printf(" %d", (int)v);
        }
    }
    putchar('\n');
}

/* One instantiate ... free cycle; n_steps < 0: up to the stop time; init 0: free the
 * instance in initialisation mode. */
static void run(const Api *api, const Job *job, int run_no, int n_steps, int print, int init) {
    char resources[8192];
    fmi2Component c;
    long steps = n_steps >= 0 ? n_steps : (long)(job->stop / job->step + 0.5);
    snprintf(resources, sizeof resources, "file://%s/resources", job->dir);
    const char *logging = getenv("FMI2_HOST_LOGGING");
    c = api->instantiate(job->id, fmi2CoSimulation, job->guid, resources, &callbacks, fmi2False,
                         logging && !strcmp(logging, "0") ? fmi2False : fmi2True);
    if (!c) die("%s: fmi2Instantiate returned NULL", job->id);
    check(api->setup(c, fmi2False, 0.0, 0.0, fmi2True, job->stop), job, "fmi2SetupExperiment");
    check(api->enter_init(c), job, "fmi2EnterInitializationMode");
    set_inputs(api, c, job, 0, 1);
    if (!init) {
        api->free_instance(c);
        return;
    }
    check(api->exit_init(c), job, "fmi2ExitInitializationMode");
    if (print) print_row(api, c, job, run_no, 0.0);
    for (long k = 0; k < steps; k++) {
        set_inputs(api, c, job, k, 0);
        check(api->do_step(c, k * job->step, job->step, fmi2True), job, "fmi2DoStep");
        if (print) print_row(api, c, job, run_no, (k + 1) * job->step);
    }
    check(api->terminate(c), job, "fmi2Terminate");
    api->free_instance(c);
}

static long rss_kb(void) {
    long pages = 0, resident = 0;
    FILE *f = fopen("/proc/self/statm", "r");
    if (!f || fscanf(f, "%ld %ld", &pages, &resident) != 2) die("cannot read /proc/self/statm");
    fclose(f);
    return resident * 4; /* 4 kB pages on x86-64 Linux */
}

static void parse_values(Job *job, const char *text) {
    char *end;
    int cap = 16;
    job->set[job->n_set].text = strdup(text);
    job->set[job->n_set].values = malloc(cap * sizeof(double));
    for (double v = strtod(text, &end); end != text; v = strtod(text, &end)) {
        if (job->set[job->n_set].n == cap)
            job->set[job->n_set].values = realloc(job->set[job->n_set].values, (cap *= 2) * sizeof(double));
        job->set[job->n_set].values[job->set[job->n_set].n++] = v;
        text = end;
    }
}

static int read_jobs(const char *path, Job *jobs, int max) {
    static char line[1 << 20];
    char word[32], kind[32];
    int n = 0;
    FILE *f = fopen(path, "r");
    if (!f) die("cannot open %s", path);
    while (fgets(line, sizeof line, f)) {
        Job *job = n ? &jobs[n - 1] : NULL;
        line[strcspn(line, "\n")] = 0;
        if (sscanf(line, "%31s", word) != 1) continue;
        if (!strcmp(word, "fmu")) {
            if (n == max) die("too many FMUs");
            job = &jobs[n++];
            memset(job, 0, sizeof *job);
            if (sscanf(line, "fmu %4095s %255s %255s %lf %lf", job->dir, job->id, job->guid,
                       &job->stop, &job->step) != 5) die("bad line: %s", line);
        } else if (!job) {
            die("a line before the first fmu line: %s", line);
        } else if (!strcmp(word, "out")) {
            if (job->n_out == MAX_ITEMS || sscanf(line, "out %31s %u", kind, &job->out[job->n_out].vr) != 2)
                die("bad line: %s", line);
            job->out[job->n_out++].kind = kind[0];
        } else {
            int offset = 0;
            if (job->n_set == MAX_ITEMS || sscanf(line, "%31s %u %n", kind, &job->set[job->n_set].vr, &offset) != 2)
                die("bad line: %s", line);
            job->set[job->n_set].kind = kind[0];
            parse_values(job, line + offset);
            job->n_set++;
        }
    }
    fclose(f);
    return n;
}

int main(int argc, char **argv) {
    static Job jobs[16];
    static Api apis[16];
    int n, cycles = argc > 2 ? atoi(argv[2]) : 0, init = !(argc > 3 && !strcmp(argv[3], "noinit"));
    if (argc < 2) die("usage: fmi2_host JOBFILE [CYCLES]");
    setvbuf(stdout, NULL, _IOLBF, 0);
    n = read_jobs(argv[1], jobs, 16);
    for (int j = 0; j < n; j++) load(&apis[j], &jobs[j]);
    if (cycles > 0) {
        for (int j = 0; j < n; j++)
            for (int k = 1; k <= cycles; k++) {
                run(&apis[j], &jobs[j], k, 1, 0, init);
                if (k == 1 || k == cycles / 10 || k == cycles)
                    printf("RSS %s %d %ld\n", jobs[j].id, k, rss_kb());
            }
    } else {
        for (int r = 1; r <= 2; r++)
            for (int j = 0; j < n; j++) run(&apis[j], &jobs[j], r, -1, 1, 1);
    }
    for (int j = 0; j < n; j++) dlclose(apis[j].lib);
    puts("DONE");
    return 0;
}
